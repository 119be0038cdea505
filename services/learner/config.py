"""Configuration of the online learner (`vlnav learner serve`) and the student actor (`vlnav student`).

Offline training takes :class:`services.learner.train.TrainConfig`; the online learner embeds one for the
network and optimiser settings it shares with offline training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from common import keys
from services.learner.model import DEFAULT_HIDDEN_SIZES


def _positive_int(name: str, value: object, allow_zero: bool = False) -> None:
    low = 0 if allow_zero else 1
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def _non_negative_number(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def check_task_names(task_profile: str, prompt_style: str) -> None:
    """ValueError unless both name a known task profile and prompt style (they end up in checkpoints)."""
    from common.task import PROFILES, PROMPT_STYLES

    if task_profile not in PROFILES:
        raise ValueError(f"task_profile must be one of {sorted(PROFILES)}, got {task_profile!r}")
    if prompt_style not in PROMPT_STYLES:
        raise ValueError(f"prompt_style must be one of {list(PROMPT_STYLES)}, got {prompt_style!r}")


@dataclass(frozen=True)
class JoinConfig:
    """How the stream joiner pairs embedding batches with expert action batches."""

    max_pending: int = 4096
    """Batches waiting for their other half; beyond it the oldest is dropped and counted as missing."""
    max_pending_bytes: int = 256 * 1024 * 1024
    """Array bytes the waiting halves may hold (64 envs x 1152 floats is 295 kB a batch); beyond it the
    oldest is dropped and counted as missing."""
    pending_timeout_s: float = 30.0
    """A half that waited this long for its partner is dropped and counted as missing (0: never)."""
    remember_joined: int = 65536
    """(worker, seq) pairs remembered after joining, so late duplicates are recognised and ignored."""

    def __post_init__(self) -> None:
        _positive_int("max_pending", self.max_pending)
        _positive_int("max_pending_bytes", self.max_pending_bytes)
        _non_negative_number("pending_timeout_s", self.pending_timeout_s)
        _positive_int("remember_joined", self.remember_joined)


@dataclass(frozen=True)
class LearnerConfig:
    """The online behaviour-cloning learner: joins the bus streams, trains, publishes policy updates."""

    run: str
    """Run whose embeddings and expert actions are learned from; policy updates go to the same run."""
    expert_actor: str = "expert"
    """Actor name whose action batches are the targets."""
    ident: str = "learner-0"
    """Service id in the liveliness token."""
    hidden_sizes: tuple[int, ...] = DEFAULT_HIDDEN_SIZES
    """Width of each hidden ReLU layer of the MLP."""
    lr: float = 1e-3
    """Initial Adam learning rate."""
    lr_half_life_steps: int = 20000
    """The learning rate halves every this many optimiser steps ..."""
    lr_final_fraction: float = 0.1
    """... but never drops below this fraction of ``lr``."""
    batch_size: int = 256
    """Samples per optimiser step, drawn uniformly from the buffer."""
    buffer_rows: int = 200_000
    """Most training samples kept; the oldest are overwritten first (a ring buffer)."""
    val_rows: int = 20_000
    """Most validation samples kept (ring buffer of held-out episodes)."""
    val_every_n_episodes: int = 10
    """Episodes whose index is a multiple of this go to validation, never to training (0: no validation)."""
    min_samples: int = 512
    """Training starts once the buffer holds this many samples."""
    steps_per_sample: float = 1.0
    """Training budget: at most this many optimiser steps' worth of samples per received sample,
    ``steps <= steps_per_sample * received / batch_size`` (0: train as fast as possible)."""
    publish_every_steps: int = 500
    """Publish a policy update after every this many optimiser steps (and always at the end)."""
    max_steps: int = 0
    """Stop after this many optimiser steps (0: until stopped)."""
    idle_exit_s: float = 0.0
    """Stop when no new sample has arrived for this long, counted from the first sample (0: never)."""
    standardize: bool = True
    """Standardise inputs; refitted on the buffer at each publication with the first layer compensated."""
    seed: int = 0
    """Seed of initialisation and minibatch sampling."""
    device: str = "cpu"
    """Torch device for training."""
    torch_threads: int = 1
    """Torch CPU threads (0: torch's default). One by default: the learner shares the machine with the
    pipeline, and contended intra-op threads made this small MLP an order of magnitude slower."""
    out: Path | None = None
    """Write the final policy as a checkpoint directory here (None: only publish it)."""
    task_profile: str = "paper"
    """Task profile of the run (common.task.PROFILES), recorded in the policy's config."""
    prompt_style: str = "spatial"
    """Prompt style of the run's instructions (common.task.PROMPT_STYLES), recorded in the policy's config."""
    inbox_size: int = 1024
    """Bounded subscriber queues: a full queue slows the must-arrive publishers instead of losing data."""
    join: JoinConfig = field(default_factory=JoinConfig)
    """Stream join settings."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run name")
        keys.chunk(self.expert_actor, "expert actor name")
        keys.chunk(self.ident, "learner id")
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        if any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive ints, got {self.hidden_sizes!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive finite number, got {self.lr!r}")
        if not (isinstance(self.lr_final_fraction, (int, float)) and 0 < self.lr_final_fraction <= 1):
            raise ValueError(f"lr_final_fraction must be in (0, 1], got {self.lr_final_fraction!r}")
        for name in ("lr_half_life_steps", "batch_size", "buffer_rows", "val_rows", "min_samples",
                     "publish_every_steps", "inbox_size"):
            _positive_int(name, getattr(self, name))
        for name in ("val_every_n_episodes", "max_steps", "seed", "torch_threads"):
            _positive_int(name, getattr(self, name), allow_zero=True)
        if self.val_every_n_episodes == 1:
            raise ValueError("val_every_n_episodes = 1 would send every episode to validation; use 0 or >= 2")
        _non_negative_number("steps_per_sample", self.steps_per_sample)
        _non_negative_number("idle_exit_s", self.idle_exit_s)
        if self.min_samples > self.buffer_rows:
            raise ValueError(f"min_samples ({self.min_samples}) exceeds buffer_rows ({self.buffer_rows})")
        if self.out is not None:
            object.__setattr__(self, "out", Path(self.out))
        check_task_names(self.task_profile, self.prompt_style)


@dataclass(frozen=True)
class StudentConfig:
    """The student actor: answers every embedding batch with the BC policy's actions."""

    run: str
    """Run whose embedding batches are answered (actions go to ``keys.act(run, actor, worker)``)."""
    checkpoint: Path | None = None
    """Checkpoint directory to act with; with ``follow`` it is the policy used until the first update."""
    follow: str | None = None
    """Run whose policy updates (``keys.policy(follow)``) are swapped in between steps."""
    actor: str = "student"
    """Actor name in the action keys and ActBatch.actor."""
    ident: str = "student-0"
    """Service id in the liveliness token."""
    first_policy_timeout_s: float = 0.0
    """With ``follow`` and no checkpoint: give up when no policy arrived in this long (0: wait forever)."""
    latest_query_timeout_s: float = 2.0
    """How long to ask the learner for its latest policy at start (a late joiner's catch-up)."""
    inbox_size: int = 256
    """Bounded embedding queue; when full the oldest batch is dropped (and counted), never the stream slowed."""
    device: str = "cpu"
    """Torch device for inference."""
    torch_threads: int = 1
    """Torch CPU threads (0: torch's default); one answers a small batch fastest on a shared machine."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run name")
        keys.chunk(self.actor, "actor name")
        keys.chunk(self.ident, "student id")
        if self.follow is not None:
            keys.chunk(self.follow, "followed run name")
        if self.checkpoint is None and self.follow is None:
            raise ValueError("the student needs a checkpoint, a run to follow, or both (got neither)")
        if self.checkpoint is not None:
            object.__setattr__(self, "checkpoint", Path(self.checkpoint))
        _non_negative_number("first_policy_timeout_s", self.first_policy_timeout_s)
        _non_negative_number("latest_query_timeout_s", self.latest_query_timeout_s)
        _positive_int("inbox_size", self.inbox_size)
        _positive_int("torch_threads", self.torch_threads, allow_zero=True)
