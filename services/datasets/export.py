"""`vlnav export`: recordings as data sets other tools read.

* ``npz``: what `vlnav learner train` reads (services/learner/data.py): ``emb`` [M, D], ``actions`` [M, 2],
  ``episodes`` [M], the 0-d strings ``model`` and ``embedding_kind``, and the task facts the recording shows
  (``profile``, ``prompt_style``, ``instruction_update``, services/learner/facts.py) so a checkpoint trained on
  the file still knows them; beside them ``episode_steps``, ``env_ids`` and ``runs`` per row. Rows are the
  recording's joined (embedding, action) pairs in canonical order (common.dataset), the same rows `learner
  train` takes from the recording itself, so both train the same policy. Beside them, per row, ``state``
  [M, 17] (the privileged state the sim observed, fields in ``common.task.STATE_FIELDS`` order), ``reward``
  [M] and ``done`` [M] (services/datasets/episode_table.py: the reward recomputed from the next step's state,
  the last step's from the episode's return; NaN where the recording cannot tell).
* ``lerobot``: a LeRobotDataset v3.0 directory (services/datasets/lerobot_export.py, docs/datasets.md).

An existing output is never replaced without ``--overwrite``; the file is written under a temporary name and
renamed into place, so a reader never sees half a file.
"""

from __future__ import annotations

import logging
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlnav.common.config import opt, paths_in
from vlnav.common.errors import UserError
from vlnav.common.vocab import OUTCOMES

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class ExportNpzConfig:
    """Write the joined (embedding, action) rows of recordings as an .npz that `vlnav learner train` reads."""

    recordings: tuple[Path, ...] = field(metadata=opt(positional=True))
    """MCAP recordings, or directories of them, read together."""
    out: Path
    """The .npz file to write."""
    actor: str = "expert"
    """Actor whose recorded actions are the targets."""
    outcomes: tuple[str, ...] = field(default=(), metadata=opt(flag="--outcome"))
    """Keep only episodes that ended so (repeatable), e.g. success."""
    overwrite: bool = False
    """Replace an existing output file (refused otherwise)."""

    def __post_init__(self) -> None:
        paths_in(self, "recordings", "name at least one recording (or a directory of them)")
        if self.out.suffix != ".npz":
            raise ValueError(f"--out must end in .npz (numpy adds it otherwise), got {str(self.out)!r}")
        bad = sorted(set(self.outcomes) - set(OUTCOMES))
        if bad:
            raise ValueError(f"unknown outcomes {bad}; known: {list(OUTCOMES)}")


@dataclass(frozen=True, kw_only=True)
class ExportLerobotConfig:
    """Write recordings as a LeRobotDataset v3.0: camera video, state, action, reward, done, the instruction as
    the task and the encoder's embeddings (docs/datasets.md)."""

    recordings: tuple[Path, ...] = field(metadata=opt(positional=True))
    """MCAP recordings, directories of them, or a pipeline run directory (its demos/), read together."""
    out: Path
    """The dataset directory to write (lerobot: LeRobotDataset(REPO_ID, root=OUT))."""
    actor: str = ""
    """Actor whose recorded actions fill `action`; default: each episode's driver (the actions applied)."""
    drivers: tuple[str, ...] = field(default=(), metadata=opt(flag="--driver"))
    """Keep only episodes this actor drove (repeatable), e.g. expert or student."""
    outcomes: tuple[str, ...] = field(default=(), metadata=opt(flag="--outcome"))
    """Keep only episodes that ended so (repeatable), e.g. success."""
    episodes: tuple[int, ...] = field(default=(), metadata=opt(flag="--episode"))
    """Keep only these recorded episode numbers (repeatable)."""
    max_episodes: int = 0
    """At most this many episodes, the first in (run, episode) order; 0: all."""
    crf: int = 18
    """H.264 quality of the camera videos: 0 lossless .. 51 worst (18: visually lossless)."""
    overwrite: bool = False
    """Replace an existing output directory (refused otherwise)."""

    def __post_init__(self) -> None:
        paths_in(self, "recordings", "name at least one recording (or a directory of them)")
        bad = sorted(set(self.outcomes) - set(OUTCOMES))
        if bad:
            raise ValueError(f"unknown outcomes {bad}; known: {list(OUTCOMES)}")
        if self.max_episodes < 0:
            raise ValueError(f"--max-episodes must be >= 0, got {self.max_episodes}")
        if not 0 <= self.crf <= 51:
            raise ValueError(f"--crf must be in 0..51, got {self.crf}")


def refuse_existing(path: Path, overwrite: bool) -> None:
    """A UserError when ``path`` exists and ``overwrite`` is off."""
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise UserError(f"{path} exists: pass --overwrite to replace it")


def export_npz(cfg: ExportNpzConfig) -> dict[str, Any]:
    """Write ``cfg.out``; returns what was written (rows, episodes, dim, model, kind, task facts)."""
    import numpy as np

    from vlnav.common import dataset
    from vlnav.services.datasets import episode_table
    from vlnav.services.learner import task_facts

    refuse_existing(cfg.out, cfg.overwrite)
    files = dataset.expand(cfg.recordings)
    demos = dataset.load(files, actor=cfg.actor, outcomes=list(cfg.outcomes) or None)
    if len(demos) == 0:
        raise UserError(
            f"no (embedding, {cfg.actor} action) rows in {[str(f) for f in files]}"
            + (f" of episodes ending {list(cfg.outcomes)}" if cfg.outcomes else "")
        )
    task = task_facts(files)
    arrays: dict[str, Any] = {
        "emb": np.ascontiguousarray(demos.emb, dtype=np.float32),
        "actions": np.ascontiguousarray(demos.actions, dtype=np.float32),
        "episodes": demos.episodes.astype(np.int64),
        "episode_steps": demos.episode_steps.astype(np.int64),
        "env_ids": demos.env_ids.astype(np.int64),
        "runs": demos.runs.astype(str),
    }
    episodes = episode_table.scan(files)
    arrays.update(episode_table.row_columns(episodes, arrays["runs"], arrays["episodes"], arrays["episode_steps"]))
    named = {
        "model": demos.model,
        "embedding_kind": demos.embedding_kind,
        "profile": task.profile,
        "prompt_style": task.prompt_style,
        "instruction_update": None if task.instruction_update is None else str(task.instruction_update),
    }
    arrays.update({k: np.array(v) for k, v in named.items() if v is not None})
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = cfg.out.with_name(f".{cfg.out.name}.tmp-{uuid.uuid4().hex[:8]}.npz")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, cfg.out)
    finally:
        tmp.unlink(missing_ok=True)
    result = {
        "out": str(cfg.out),
        "rows": len(demos),
        "episodes": int(np.unique(arrays["episodes"]).size),
        "dim": int(arrays["emb"].shape[1]),
        **{k: v for k, v in named.items()},
        "recordings": [str(f) for f in files],
    }
    log.info("exported %s", result)
    return result
