"""Offline training data for `vlnav learner train`: arrays from ``.npz`` files or MCAP recordings.

An ``.npz`` holds ``emb`` [M, D] float, ``actions`` [M, 2] float and ``episodes`` [M] int, and may hold
``model`` and ``embedding_kind`` (0-d strings) naming the encoder and the embedding kind (``kind`` in files
exported before vlnav spelt it so: still read). MCAP recordings are read with
the recorder's dataset reader (common/dataset.py), which joins embeddings with an actor's actions by ids.
A directory stands for every ``*.npz`` and ``*.mcap`` file in it.
"""

from __future__ import annotations

import logging
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.common.dataset import Rows
from vlnav.common.errors import UserError

logger = logging.getLogger(__name__)

SUFFIXES = (".npz", ".mcap")


class DataError(UserError):
    """Training data that cannot be read or used: a missing or unreadable file, no samples, files that disagree."""


def expand(paths: list[Path]) -> list[Path]:
    """Files named, plus the ``*.npz`` / ``*.mcap`` files of directories named, sorted; DataError if none."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.suffix in SUFFIXES and f.is_file())
            if not found:
                raise DataError(f"directory {p} holds no .npz or .mcap files")
            files += found
        elif p.is_file():
            if p.suffix not in SUFFIXES:
                raise DataError(f"{p}: unknown data file type {p.suffix!r} (expected .npz or .mcap)")
            files.append(p)
        else:
            raise DataError(f"{p} does not exist")
    return files


def load(paths: list[Path], actor: str = "expert", outcomes: list[str] | None = None) -> Rows:
    """Read and concatenate every file; episode ids stay as recorded (global per run).

    All MCAP files are read together, so a run split over several files joins across them. ``actor``
    and ``outcomes`` (keep only episodes that ended so) apply to MCAP recordings.

    Raises:
        DataError: a file is unreadable, lacks an array, holds no samples, or the files disagree on
            encoder, embedding kind or embedding size.
    """
    files = expand(paths)
    parts = [_load_npz(f) for f in files if f.suffix == ".npz"]
    mcaps = [f for f in files if f.suffix == ".mcap"]
    if mcaps:
        parts.append(_load_mcap(mcaps, actor, outcomes))
    for p in parts:
        if len(p.actions) == 0:
            raise DataError(f"no training samples in {p.files or [str(f) for f in files]}")
    models = {p.model for p in parts if p.model}
    if len(models) > 1:
        raise DataError(f"the data files come from different encoders: {sorted(models)}")
    kinds = {p.embedding_kind for p in parts if p.embedding_kind}
    if len(kinds) > 1:
        raise DataError(f"the data files hold different embedding kinds: {sorted(kinds)}")
    dims = {p.emb.shape[1] for p in parts}
    if len(dims) > 1:
        raise DataError(f"the data files have different embedding sizes: {sorted(dims)}")
    stats: dict[str, Any] = {}
    for p in parts:
        stats.update(p.stats)
    return Rows(
        emb=np.concatenate([p.emb for p in parts]),
        actions=np.concatenate([p.actions for p in parts]),
        episodes=np.concatenate([p.episodes for p in parts]),
        model=models.pop() if models else None,
        embedding_kind=kinds.pop() if kinds else None,
        files=[str(f) for f in files],
        stats=stats,
    )


EPISODES_PER_RUN = 1 << 40
"""Room for each run's episode indices in the ids of :func:`episode_ids`."""


def episode_ids(runs: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """Episode ids unique across runs: a recording's episode indices are global per run only, and data of
    several runs (DAgger's iterations beside the demonstrations) must not share an id (the validation split
    and the memory of services/learner/context.py go by episode). The first run's ids are its indices."""
    if len(runs) == 0:
        return episodes
    codes = np.unique(runs.astype(str), return_inverse=True)[1].astype(np.int64)
    return codes * EPISODES_PER_RUN + episodes.astype(np.int64)


def _load_npz(path: Path) -> Rows:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("emb", "actions", "episodes") if k not in z.files]
            if missing:
                raise DataError(f"{path}: missing arrays {missing} (has {z.files})")
            model = str(z["model"]) if "model" in z.files else None
            # "kind": the name before vlnav spelt each concept once (common/vocab.py); old exports still read.
            kind_key = next((k for k in ("embedding_kind", "kind") if k in z.files), None)
            embedding_kind = str(z[kind_key]) if kind_key is not None else None
            return Rows(
                emb=z["emb"],
                actions=z["actions"],
                episodes=z["episodes"],
                model=model,
                embedding_kind=embedding_kind,
                files=[str(path)],
            )
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise DataError(f"{path}: not a readable .npz: {exc}") from None


def _load_mcap(paths: list[Path], actor: str, outcomes: list[str] | None) -> Rows:
    from vlnav.common import dataset

    try:
        demos = dataset.load(paths, actor=actor, outcomes=outcomes)
    except dataset.RecordingError as exc:
        raise DataError(str(exc)) from None
    logger.info("read %d joined rows from %d recordings: %s", len(demos), len(paths), demos.stats)
    return Rows(
        emb=demos.emb,
        actions=demos.actions,
        episodes=episode_ids(demos.runs, demos.episodes),
        model=demos.model,
        embedding_kind=demos.embedding_kind,
        files=[str(p) for p in paths],
        stats={"recording_stats": demos.stats},
    )
