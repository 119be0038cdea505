"""The files of a LeRobotDataset v3.0, written with pyarrow and PyAV alone (no lerobot import: lerobot needs
Python 3.12 and its own torch, vlnav keeps its own).

What lerobot 0.7.1 reads (``lerobot.datasets.io_utils`` / ``dataset_metadata``), and so what is written:

* ``meta/info.json``: ``codebase_version`` "v3.0", an integer ``fps``, ``features`` (dtype, shape, names;
  a video feature also ``info`` with the stream's codec, size and pixel format), the totals, ``chunks_size``
  and the ``data_path`` / ``video_path`` templates. Keys lerobot does not know are dropped with a warning on
  load, so vlnav's own facts go to ``meta/vlnav.json`` instead.
* ``meta/tasks.parquet``: one row per task string, the string as the pandas index and ``task_index``; the
  pandas metadata that makes the string the index is written by hand (pandas is not a vlnav dependency).
* ``meta/episodes/chunk-000/file-000.parquet``: per episode its tasks, length, data file and global frame
  range, and per video key its file and time range; extra columns (``vlnav/...``) are kept by lerobot, so
  ``episode_filter`` can select on them.
* ``meta/stats.json``: min, max, mean, std, count and the 1/10/50/90/99 % quantiles of every feature
  (images: per channel, in [0, 1], shape [3, 1, 1], as lerobot computes them).
* ``data/chunk-000/file-000.parquet``: one row per frame, one row group per episode.
* ``videos/<key>/chunk-CCC/file-FFF.mp4``: one H.264 file per episode (file index = episode index; the
  layout allows any split, and one file per episode lets episodes be encoded as they arrive, interleaved).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
"""Files per chunk directory (lerobot's default)."""
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)

INDEX_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
"""The columns every LeRobot frame has (lerobot's DEFAULT_FEATURES)."""


def chunk_file(index: int) -> dict[str, int]:
    """Chunk and file index of the ``index``-th file of a kind."""
    return {"chunk_index": index // CHUNKS_SIZE, "file_index": index % CHUNKS_SIZE}


# --- videos ----------------------------------------------------------------------------------------------


@dataclass
class VideoWriter:
    """One episode's MP4, fed frames in step order (frames that come early wait in ``pending``)."""

    path: Path
    fps: int
    crf: int
    container: Any = None
    stream: Any = None
    frames: int = 0
    pending: dict[int, np.ndarray] = field(default_factory=dict)
    """Frames of later steps that arrived before an earlier one (another file's batch, a resend)."""

    def add(self, step: int, image: np.ndarray) -> bool:
        """Take the image of ``step``; False when that step came before (recorded twice)."""
        if step < self.frames or step in self.pending:
            return False
        self.pending[step] = np.ascontiguousarray(image, dtype=np.uint8)
        while self.frames in self.pending:
            self._encode(self.pending.pop(self.frames))
        return True

    def _encode(self, image: np.ndarray) -> None:
        import av

        if self.container is None:
            h, w = image.shape[:2]
            if h % 2 or w % 2:
                raise ValueError(f"H.264 in yuv420p needs even image sizes, got {w}x{h}")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.container = av.open(str(self.path), mode="w", format="mp4")
            self.stream = self.container.add_stream("libx264", rate=Fraction(self.fps))
            self.stream.width, self.stream.height, self.stream.pix_fmt = w, h, "yuv420p"
            # A keyframe every second frame, as lerobot encodes: a random frame decodes after one other.
            self.stream.options = {"crf": str(self.crf), "g": "2", "preset": "medium"}
        frame = av.VideoFrame.from_ndarray(image, format="rgb24")
        frame.pts = self.frames
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = None

    def info(self) -> dict[str, Any]:
        """The ``info`` of the video feature, read back from the file as lerobot's own writer does."""
        import av

        with av.open(str(self.path)) as f:
            s = f.streams.video[0]
            return {
                "video.height": s.height,
                "video.width": s.width,
                "video.codec": s.codec_context.codec.canonical_name,
                "video.pix_fmt": s.pix_fmt,
                "video.is_depth_map": False,
                "video.fps": self.fps,
                "video.channels": 3,
                "has_audio": False,
            }


# --- statistics ------------------------------------------------------------------------------------------


def array_stats(values: np.ndarray) -> dict[str, list[Any]]:
    """Per-dimension stats of frames ``values`` [M, ...] (lerobot's keys)."""
    v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    out: dict[str, list[Any]] = {
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
        "mean": v.mean(axis=0).tolist(),
        "std": v.std(axis=0).tolist(),
        "count": [len(v)],
    }
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(v, q, axis=0).tolist()
    return out


@dataclass
class ImageStats:
    """Per-channel stats of uint8 images from one 256-bin histogram per channel: exact, in bounded memory."""

    hist: np.ndarray = field(default_factory=lambda: np.zeros((3, 256), dtype=np.int64))
    frames: int = 0

    def add(self, image: np.ndarray) -> None:
        for c in range(3):
            self.hist[c] += np.bincount(image[..., c].ravel(), minlength=256)
        self.frames += 1

    def stats(self) -> dict[str, Any]:
        levels = np.arange(256, dtype=np.float64) / 255.0
        n = self.hist.sum(axis=1).astype(np.float64)
        mean = (self.hist * levels).sum(axis=1) / n
        std = np.sqrt((self.hist * levels**2).sum(axis=1) / n - mean**2)
        cdf = np.cumsum(self.hist, axis=1) / n[:, None]

        def per_channel(x: np.ndarray) -> list[Any]:
            return [[[float(c)]] for c in x]

        out: dict[str, Any] = {
            "min": per_channel(np.array([levels[np.flatnonzero(h)[0]] for h in self.hist])),
            "max": per_channel(np.array([levels[np.flatnonzero(h)[-1]] for h in self.hist])),
            "mean": per_channel(mean),
            "std": per_channel(np.maximum(std, 0.0)),
            "count": [self.frames],
        }
        for q in QUANTILES:
            out[f"q{round(q * 100):02d}"] = per_channel(np.array([levels[np.searchsorted(c, q)] for c in cdf]))
        return out


# --- tables ----------------------------------------------------------------------------------------------


def arrow_column(values: np.ndarray, dtype: str) -> Any:
    """A per-frame column: a scalar for shape [1], else a fixed-size list (what lerobot's schema casts to)."""
    import pyarrow as pa

    arr = np.asarray(values)
    if arr.ndim == 1:
        return pa.array(arr.astype(dtype))
    flat = pa.array(np.ascontiguousarray(arr.reshape(-1)).astype(dtype))
    return pa.FixedSizeListArray.from_arrays(flat, arr.shape[1])


def write_frames(path: Path, columns: dict[str, Any], episode_lengths: list[int]) -> None:
    """The data parquet: ``columns`` (arrow arrays), one row group per episode (lerobot's layout)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(columns)
    path.parent.mkdir(parents=True, exist_ok=True)
    with pq.ParquetWriter(str(path), table.schema, compression="snappy") as writer:
        start = 0
        for n in episode_lengths:
            writer.write_table(table.slice(start, n), row_group_size=max(n, 1))
            start += n


def write_tasks(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet``: the task strings as the pandas index, ``task_index`` their position."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)), "task": pa.array(tasks)})
    # The pandas metadata pandas.read_parquet reads to rebuild the index (as DataFrame.to_parquet writes it).
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": None}
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


def write_episodes(path: Path, rows: list[dict[str, Any]]) -> None:
    """``meta/episodes/...parquet``: one row per episode (``rows`` share their keys)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns = {k: [r[k] for r in rows] for k in rows[0]}
    types = {"tasks": pa.list_(pa.string())}
    table = pa.table({k: pa.array(v, type=types.get(k)) for k, v in columns.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


def write_json(path: Path, doc: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n")
