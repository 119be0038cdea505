"""Settings of one sim worker (`vlnav sim`): which envs it steps, which episodes it runs, who drives it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlnav.common import keys
from vlnav.common.config import opt
from vlnav.common.task import PROFILES, Task
from vlnav.common.vocab import OBS_MODES

MIX_ACTOR = "expert"
"""The actor whose actions ``expert_mix`` mixes in."""


@dataclass(frozen=True)
class SimConfig:
    """One sim worker: N envs of one task profile, driven over the bus by one actor."""

    run: str = "default"
    """Run name: every key starts with vlnav/<run>/."""

    worker_index: int = 0
    """This worker's index i among ``num_workers``: it runs global episodes i, i+W, i+2W, ..."""

    num_workers: int = 1
    """W, the number of sim workers of the run that share the episode indices."""

    worker_id: str = field(default="", metadata=opt(flag="--id"))
    """Id on the bus (key chunk); empty means ``sim<worker_index>``."""

    num_envs: int = field(default=8, metadata=opt(aliases=("--envs",)))
    """Envs stepped together; each step publishes one batch with one row per active env."""

    driver: str = "expert"
    """Actor whose action batches are applied (keys.act(run, driver, worker))."""

    driver_service: str = ""
    """Liveliness service kind that shows the driver is up; empty means the same as ``driver``."""

    expert_mix: float = 0.0
    """DAgger's beta: the probability, per row and step, that the expert's action (keys.act(run, "expert",
    worker)) is applied instead of the driver's; the draw is seeded by (seed, episode, step), so runs repeat.
    A step then waits for both answers. 0: the driver alone."""

    profile: str = field(default="paper", metadata=opt(choices=tuple(sorted(PROFILES))))
    """Task profile (common.task.PROFILES); `--show-profile` prints what it holds."""

    task_overrides: tuple[tuple[str, Any], ...] = field(
        default=(), metadata=opt(flag="--task", parse=lambda items: parse_overrides(items), cli_type=list[str])
    )
    """Task fields replacing the profile's, as field=value (repeatable), e.g. --task prompt_style=color-only."""

    evaluation: bool = field(default=False, metadata=opt(flag="--eval"))
    """Use the profile's evaluation spawn ranges instead of the training ones."""

    episodes: int = 0
    """K, the run's total number of episodes (all workers together); 0 runs until stopped."""

    seed: int = 0
    """Run seed; with an episode index it fixes that episode's start pose and target."""

    obs_mode: str = field(default="pixels", metadata=opt(choices=OBS_MODES))
    """'pixels' renders ego images and routes each batch to a live encoder; 'state' sends state only."""

    wait_emb: bool = True
    """In pixels mode, a step also waits for the batch's embeddings (flow control for the encoder)."""

    splits: int = 1
    """Env groups stepped alternately (double buffering with 2): one group steps while the other's
    actions are being computed. Group g's k-th batch has seq k * splits + g."""

    resend_after_s: float = 5.0
    """A batch whose action (or embedding) has not arrived after this long (or 3x the slowest of the last 16
    replies, if longer: a full-size encoder on a CPU) is published again (same seq)."""

    max_steps: int = 0
    """Stop after this many batches (benchmarks); 0 means no limit."""

    wait_for: tuple[str, ...] = ()
    """A service (kind or kind/id, e.g. evaluator/expert) that must be on the bus before the first episode
    starts (repeatable): an evaluator started beside the worker then sees every episode end."""

    stats_every_s: float = 10.0
    """How often the worker logs its rate and counters."""

    drain_s: float = 10.0
    """At the end, how long the worker keeps its session open for the run's recorders to confirm that its
    episodes are on disk (the drain barrier, docs/protocol.md); 0 closes at once. Without it a worker that
    exits right after its last put can take samples still in its queues with it."""

    record_check_s: float = 1.0
    """While a recorder is in the run (and drain_s > 0), how often the worker asks the recorders which of
    its batches and episode events are on disk. It keeps a copy of each until every live recorder has it,
    and publishes again what a recorder that has caught up still lacks a second after it went out, so a
    recorder killed and restarted with --resume loses nothing (docs/recording.md). 0 turns this off."""

    retain_mb: float = 1024.0
    """Most megabytes of such copies; beyond it the oldest go (counted as unretained): a recorder down for
    longer than that many megabytes of this worker's batches takes is left without them."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run")
        if self.worker_id:
            keys.chunk(self.worker_id, "worker_id")
        keys.chunk(self.driver, "driver")
        if self.driver_service:
            keys.chunk(self.driver_service, "driver_service")
        for name in ("num_workers", "num_envs", "splits"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not _is_int(self.worker_index) or not 0 <= self.worker_index < self.num_workers:
            raise ValueError(
                f"worker_index must be an int in [0, num_workers={self.num_workers}), got {self.worker_index!r}"
            )
        for name in ("episodes", "seed", "max_steps"):
            value = getattr(self, name)
            if not _is_int(value) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
        if self.splits > self.num_envs:
            raise ValueError(f"splits must be <= num_envs={self.num_envs}, got {self.splits!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}")
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {self.obs_mode!r}")
        for spec in self.wait_for:
            for part in spec.split("/", 1):
                keys.chunk(part, "wait_for")
        for name in ("resend_after_s", "stats_every_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        if not (isinstance(self.expert_mix, (int, float)) and 0.0 <= self.expert_mix <= 1.0):
            raise ValueError(f"expert_mix must be a probability in [0, 1], got {self.expert_mix!r}")
        if self.expert_mix > 0 and self.driver == MIX_ACTOR:
            raise ValueError(
                f"expert_mix mixes the expert into another driver's actions; the driver is {self.driver!r}"
            )
        for name in ("drain_s", "record_check_s", "retain_mb"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        self.task()  # validates the overrides now, not at the first step

    @property
    def ident(self) -> str:
        """The worker's id on the bus."""
        return self.worker_id or f"sim{self.worker_index}"

    @property
    def driver_kind(self) -> str:
        """Liveliness service kind watched for the driver."""
        return self.driver_service or self.driver

    @property
    def mixes(self) -> bool:
        """Whether a step also waits for the expert's answer (``expert_mix`` > 0)."""
        return self.expert_mix > 0

    @property
    def waits_for_emb(self) -> bool:
        """Whether a step is complete only once its embeddings were seen."""
        return self.obs_mode == "pixels" and self.wait_emb

    def task(self) -> Task:
        """The common.task.Task this worker simulates (profile + overrides, evaluation spawn if asked)."""
        from vlnav.common.task import get_profile

        task = get_profile(self.profile, **dict(self.task_overrides))
        return task.for_evaluation() if self.evaluation else task

    def my_episodes(self) -> range | None:
        """Global episode indices of this worker (None = unbounded: i, i+W, ... forever)."""
        if self.episodes == 0:
            return None
        return range(self.worker_index, self.episodes, self.num_workers)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse_overrides(items: list[str] | tuple[str, ...]) -> tuple[tuple[str, Any], ...]:
    """``["field=value", ...]`` -> (field, value) pairs, values parsed as JSON when they parse, else text."""
    import json

    out = []
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or not name:
            raise ValueError(f"task override must look like field=value, got {item!r}")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        out.append((name.strip(), value))
    return tuple(out)


@dataclass(frozen=True)
class SnapshotConfig:
    """`vlnav sim-render`: an ego frame and a top-down frame of one episode, as PNG (the README's pictures)."""

    out: Path = Path("docs/img")
    """Folder for ego.png and top.png."""
    profile: str = field(default="paper", metadata=opt(choices=tuple(sorted(PROFILES))))
    """Task profile."""
    seed: int = 0
    """Run seed."""
    episode: int = 0
    """Episode index."""
    steps: int = 20
    """Pursuit steps driven before the snapshot."""
    top_px: int = 512
    """Side of the top-down image in pixels."""

    def __post_init__(self) -> None:
        for name in ("seed", "episode", "steps"):
            value = getattr(self, name)
            if not _is_int(value) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
        if not _is_int(self.top_px) or not 16 <= self.top_px <= 4096:
            raise ValueError(f"top_px must be an int in [16, 4096], got {self.top_px!r}")
