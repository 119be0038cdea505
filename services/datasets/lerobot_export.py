"""`vlnav export lerobot`: recorded episodes as a LeRobotDataset v3.0 (the files: lerobot_format.py; what
each feature holds: docs/datasets.md).

One frame per recorded step of an episode: the ego camera image (``observation.images.ego``, an MP4 per
episode), the privileged state, the encoder's embedding of the step, the chosen actor's action (by default
the driver's, the action that moved the robot), the reward and done flags of the step (episode_table.py)
and the step's instruction as its task. Only whole episodes are written: ended, with every step observed,
embedded and answered by the actor; the others are counted by reason in the result and in meta/vlnav.json.

Episodes are numbered 0..N-1 in (run, episode) order, whatever order the workers' batches were recorded in,
so the same recordings give the same dataset. The directory is written under a temporary name beside
``--out`` and renamed into place at the end: a failed export leaves nothing half-written at ``--out``.
"""

from __future__ import annotations

import logging
import shutil
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common import dataset
from vlnav.common import task as task_mod
from vlnav.common.errors import UserError
from vlnav.common.outputs import output_dir
from vlnav.services.datasets import episode_table
from vlnav.services.datasets import lerobot_format as fmt
from vlnav.services.datasets.episode_table import Episode, EpisodeKey
from vlnav.services.datasets.export import ExportLerobotConfig, refuse_existing

log = logging.getLogger(__name__)

CAMERA_KEY = "observation.images.ego"
ACTION_NAMES = ["left_wheel", "right_wheel"]
PIPELINE_DEMOS = "demos"
"""The folder of a pipeline run directory that holds its demonstration recordings (services/experiments/pipeline.py)."""


def recordings_of(paths: tuple[Path, ...]) -> list[Path]:
    """The MCAP files named: files, directories of them, or a pipeline run directory (its demos/)."""
    resolved = []
    for p in paths:
        if p.is_dir() and not any(p.glob("*.mcap")) and any((p / PIPELINE_DEMOS).glob("*.mcap")):
            log.info("%s: a pipeline run directory; exporting its demonstrations (%s/)", p, PIPELINE_DEMOS)
            p = p / PIPELINE_DEMOS
        resolved.append(p)
    return dataset.expand(resolved)


def _require_av_and_arrow() -> None:
    try:
        import av  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as exc:
        raise UserError(
            f"export lerobot needs pyarrow and PyAV ({exc.name} is missing): pip install 'vlnav[dataset]'"
        ) from None


def export_lerobot(cfg: ExportLerobotConfig) -> dict[str, Any]:
    """Write the dataset at ``cfg.out``; returns what was written (episodes, frames, tasks, skipped, ...)."""
    _require_av_and_arrow()
    refuse_existing(cfg.out, cfg.overwrite)
    if cfg.out.exists() and not cfg.out.is_dir():
        raise UserError(f"--out {cfg.out}: it is a file, not a dataset directory")
    output_dir(cfg.out.parent)  # the dataset is written beside --out, then renamed into place
    files = recordings_of(cfg.recordings)
    events = episode_table.episode_events(files)  # a file that is no MCAP fails here, before any work
    wanted = _selection(cfg, events)
    if not wanted:
        raise UserError(f"{_named(files)}: no ended episode {_filters(cfg)}({len(events)} episodes recorded)")
    task = episode_table.task_of(events[k] for k in wanted)
    fps = int(round(task.policy_rate_hz))
    staging = cfg.out.with_name(f".{cfg.out.name}.tmp-{uuid.uuid4().hex[:8]}")
    videos: dict[EpisodeKey, fmt.VideoWriter] = {}
    image_stats: dict[EpisodeKey, fmt.ImageStats] = {}

    def on_image(ep: Episode, step: int, image: np.ndarray) -> None:
        writer = videos.get(ep.key)
        if writer is None:
            writer = videos[ep.key] = fmt.VideoWriter(staging / "incoming" / f"{len(videos)}.mp4", fps, cfg.crf)
            image_stats[ep.key] = fmt.ImageStats()
        if writer.add(step, image):
            image_stats[ep.key].add(image)

    try:
        episodes = episode_table.scan(files, lambda ep: ep.key in wanted, on_image)
        for writer in videos.values():
            writer.close()
        if not videos:
            raise UserError(
                f"{_named(files)}: the recording holds no camera images (its sims ran in state mode, as "
                "`vlnav expert evaluate` runs them): a LeRobot dataset needs the ego camera"
            )
        result = _write(cfg, files, episodes, videos, image_stats, task, fps, staging)
        if cfg.out.is_dir() and not cfg.out.is_symlink():
            shutil.rmtree(cfg.out)
        elif cfg.out.exists() or cfg.out.is_symlink():
            cfg.out.unlink()
        staging.rename(cfg.out)
    finally:
        for writer in videos.values():
            writer.close()
        shutil.rmtree(staging, ignore_errors=True)
    log.info("exported %s", {k: v for k, v in result.items() if k != "recordings"})
    return result


def _selection(cfg: ExportLerobotConfig, events: dict[EpisodeKey, Episode]) -> set[EpisodeKey]:
    """Ended episodes the options keep, the first ``max_episodes`` of them in (run, episode) order."""
    keys = sorted(
        k
        for k, ep in events.items()
        if ep.steps is not None
        and ep.steps > 0
        and (not cfg.outcomes or ep.outcome in cfg.outcomes)
        and (not cfg.drivers or ep.driver in cfg.drivers)
        and (not cfg.episodes or ep.episode in cfg.episodes)
    )
    return set(keys[: cfg.max_episodes] if cfg.max_episodes else keys)


def _filters(cfg: ExportLerobotConfig) -> str:
    parts = [
        f"{name} {list(values)} " for name, values in (("ending", cfg.outcomes), ("driven by", cfg.drivers)) if values
    ]
    if cfg.episodes:
        parts.append(f"numbered {list(cfg.episodes)} ")
    return "".join(parts)


def _named(files: list[Path]) -> str:
    return str(files[0]) if len(files) == 1 else f"{files[0]} (and {len(files) - 1} more files)"


def _rows(files: list[Path], actors: set[str]) -> dict[str, tuple[dataset.Demonstrations, dict[Any, int]]]:
    """Per actor: its joined (embedding, action) rows and (run, episode, step) -> row."""
    out = {}
    for actor in sorted(actors):
        demos = dataset.load(files, actor=actor)
        where = {
            (str(r), int(e), int(s)): i
            for i, (r, e, s) in enumerate(zip(demos.runs, demos.episodes, demos.episode_steps, strict=True))
        }
        out[actor] = (demos, where)
    return out


def _whole_episodes(
    cfg: ExportLerobotConfig,
    episodes: dict[EpisodeKey, Episode],
    videos: dict[EpisodeKey, fmt.VideoWriter],
    rows: dict[str, tuple[dataset.Demonstrations, dict[Any, int]]],
) -> tuple[list[tuple[Episode, str, np.ndarray]], Counter[str]]:
    """(episode, actor, its row per step) of each whole episode in (run, episode) order, and the others
    counted by what they lack."""
    skipped: Counter[str] = Counter()
    kept: list[tuple[Episode, str, np.ndarray]] = []
    for key in sorted(episodes):
        ep = episodes[key]
        actor = cfg.actor or ep.driver
        where = rows[actor][1]
        found = [where.get((ep.run, ep.episode, t), -1) for t in range(ep.steps or 0)]
        if not ep.complete:
            skipped["steps missing from the recording"] += 1
        elif key not in videos or videos[key].frames != ep.steps:
            skipped["camera images missing"] += 1
        elif min(found, default=-1) < 0:
            skipped[f"embeddings or {actor} actions missing"] += 1
        else:
            kept.append((ep, actor, np.asarray(found)))
    return kept, skipped


def _episode_row(n: int, ep: Episode, actor: str, tasks: list[str], first_frame: int, fps: int) -> dict[str, Any]:
    """Episode ``n``'s row of meta/episodes: lerobot's columns, then vlnav's (``vlnav/...``)."""
    steps = len(tasks)
    video = fmt.chunk_file(n)
    return {
        "episode_index": n,
        "tasks": list(dict.fromkeys(tasks)),
        "length": steps,
        "data/chunk_index": 0,
        "data/file_index": 0,
        "dataset_from_index": first_frame,
        "dataset_to_index": first_frame + steps,
        f"videos/{CAMERA_KEY}/chunk_index": video["chunk_index"],
        f"videos/{CAMERA_KEY}/file_index": video["file_index"],
        f"videos/{CAMERA_KEY}/from_timestamp": 0.0,
        f"videos/{CAMERA_KEY}/to_timestamp": steps / fps,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
        "vlnav/run": ep.run,
        "vlnav/episode": ep.episode,
        "vlnav/worker": ep.worker,
        "vlnav/env_id": ep.env_id,
        "vlnav/driver": ep.driver,
        "vlnav/actor": actor,
        "vlnav/target": ep.target_name,
        "vlnav/outcome": ep.outcome,
        "vlnav/return": ep.ret,
    }


def _write(
    cfg: ExportLerobotConfig,
    files: list[Path],
    episodes: dict[EpisodeKey, Episode],
    videos: dict[EpisodeKey, fmt.VideoWriter],
    image_stats: dict[EpisodeKey, fmt.ImageStats],
    task: task_mod.Task,
    fps: int,
    staging: Path,
) -> dict[str, Any]:
    rows = _rows(files, {cfg.actor or ep.driver for ep in episodes.values()})
    kept, skipped = _whole_episodes(cfg, episodes, videos, rows)
    if not kept:
        raise UserError(f"{_named(files)}: no whole episode to export (skipped: {dict(skipped)})")

    tasks: dict[str, int] = {}
    cols: dict[str, list[np.ndarray]] = {
        k: []
        for k in (
            "observation.state",
            "observation.embedding",
            "action",
            "next.reward",
            "next.done",
            "next.success",
            *fmt.INDEX_FEATURES,
        )
    }
    episode_rows: list[dict[str, Any]] = []
    stats_img = fmt.ImageStats()
    frame = 0
    demo_model = demo_kind = None
    for n, (ep, actor, idx) in enumerate(kept):
        demos = rows[actor][0]
        demo_model, demo_kind = demos.model, demos.embedding_kind
        steps = len(idx)
        ep_tasks = [ep.instructions[t] for t in range(steps)]
        for text in ep_tasks:
            tasks.setdefault(text, len(tasks))
        done = ep.dones()
        cols["observation.state"].append(ep.state_array())
        cols["observation.embedding"].append(np.asarray(demos.emb[idx], dtype=np.float32))
        cols["action"].append(np.asarray(demos.actions[idx], dtype=np.float32))
        cols["next.reward"].append(ep.rewards(task))
        cols["next.done"].append(done)
        cols["next.success"].append(done & (ep.outcome == "success"))
        cols["timestamp"].append((np.arange(steps) / fps).astype(np.float32))
        cols["frame_index"].append(np.arange(steps, dtype=np.int64))
        cols["episode_index"].append(np.full(steps, n, dtype=np.int64))
        cols["index"].append(np.arange(frame, frame + steps, dtype=np.int64))
        cols["task_index"].append(np.asarray([tasks[t] for t in ep_tasks], dtype=np.int64))
        video = fmt.VIDEO_PATH.format(video_key=CAMERA_KEY, **fmt.chunk_file(n))
        (staging / video).parent.mkdir(parents=True, exist_ok=True)
        videos[ep.key].path.rename(staging / video)
        videos[ep.key].path = staging / video
        stats_img.hist += image_stats[ep.key].hist
        stats_img.frames += image_stats[ep.key].frames
        episode_rows.append(_episode_row(n, ep, actor, ep_tasks, frame, fps))
        frame += steps

    shutil.rmtree(staging / "incoming", ignore_errors=True)  # what is left: episodes not exported
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    emb_dim = int(arrays["observation.embedding"].shape[1])
    video_info = videos[kept[0][0].key].info()
    h, w = int(video_info["video.height"]), int(video_info["video.width"])
    features = _features(emb_dim, h, w, video_info)
    dtypes = {k: f["dtype"] for k, f in features.items()}
    fmt.write_frames(
        staging / fmt.DATA_PATH.format(chunk_index=0, file_index=0),
        {k: fmt.arrow_column(v, dtypes[k]) for k, v in arrays.items()},
        [r["length"] for r in episode_rows],
    )
    fmt.write_episodes(staging / fmt.EPISODES_PATH, episode_rows)
    fmt.write_tasks(staging / fmt.TASKS_PATH, list(tasks))
    stats = {k: fmt.array_stats(v) for k, v in arrays.items()}
    stats[CAMERA_KEY] = stats_img.stats()
    fmt.write_json(staging / "meta/stats.json", stats)
    info = {
        "codebase_version": fmt.CODEBASE_VERSION,
        "robot_type": "vlnav-jetbot",
        "total_episodes": len(kept),
        "total_frames": frame,
        "total_tasks": len(tasks),
        "chunks_size": fmt.CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(kept)}"},
        "data_path": fmt.DATA_PATH,
        "video_path": fmt.VIDEO_PATH,
        "features": features,
    }
    fmt.write_json(staging / "meta/info.json", info)
    result = {
        "out": str(cfg.out),
        "episodes": len(kept),
        "frames": frame,
        "tasks": len(tasks),
        "fps": fps,
        "image_size": [h, w],
        "encoder": demo_model,
        "embedding_kind": demo_kind,
        "embedding_dim": emb_dim,
        "profile": task.name,
        "actor": cfg.actor or "driver",
        "outcomes": dict(Counter(str(ep.outcome) for ep, _, _ in kept)),
        "skipped_episodes": dict(skipped),
        "recordings": [str(f) for f in files],
    }
    fmt.write_json(staging / "meta/vlnav.json", result)
    return result


def _features(emb_dim: int, h: int, w: int, video: dict[str, Any]) -> dict[str, Any]:
    return {
        CAMERA_KEY: {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": video,
        },
        "observation.state": {"dtype": "float32", "shape": [task_mod.state_dim], "names": list(task_mod.STATE_FIELDS)},
        "observation.embedding": {"dtype": "float32", "shape": [emb_dim], "names": None},
        "action": {"dtype": "float32", "shape": [2], "names": ACTION_NAMES},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
        **fmt.INDEX_FEATURES,
    }
