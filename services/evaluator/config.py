"""Settings of an evaluation (`vlnav evaluate`) and of the whole embedded experiment (`vlnav pipeline`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from common import keys
from common.task import PROFILES, PROMPT_STYLES

DRIVERS = ("student", "expert")
EXPERT_POLICIES = ("pursuit", "ppo", "scripted")
"""pursuit | ppo: `vlnav expert serve`; scripted: the sim's scripted pursuit actor (fast start, tests)."""
EMB_KINDS = ("joint", "image", "text")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _positive_s(name: str, v: Any) -> None:
    if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")


@dataclass(frozen=True)
class EvalConfig:
    """One policy evaluated on episodes 0..episodes-1 of one seed, over the bus."""

    run: str = "eval"
    """Run name whose episode events are collected (and under which embedded services start)."""

    driver: str = "student"
    """Actor that drives the sim workers: student | expert."""

    episodes: int = 100
    """Episodes 0..episodes-1 are evaluated; with the seed they fix start poses and targets."""

    seed: int = 1000
    """Evaluation seed; paired comparisons use the same seed for every policy."""

    profile: str = "paper"
    """Task profile (common.task.PROFILES)."""

    prompt_style: str = "spatial"
    """Instruction style of the sim workers: spatial | color-only."""

    checkpoint: str = ""
    """Student checkpoint (safetensors) for an embedded student; required when driver=student starts one."""

    model: str = "tiny-siglip"
    """Encoder model for an embedded encoder (hub id, local directory or tiny-*)."""

    emb_kind: str = "joint"
    """Embedding an embedded encoder computes: joint | image | text."""

    expert_policy: str = "ppo"
    """Embedded expert: pursuit (analytic) | ppo."""

    expert_checkpoint: str = ""
    """PPO expert weights for ``expert_policy=ppo`` (empty: the expert service's default)."""

    workers: int = 2
    """Embedded sim workers."""

    envs: int = 4
    """Envs per embedded sim worker."""

    timeout_s: float = 900.0
    """Give up when the episodes have not all ended after this long."""

    start_timeout_s: float = 180.0
    """How long embedded services may take to show their liveliness tokens."""

    embedded: str = "auto"
    """auto: start services only when no sim worker of the run is alive; always; never."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run")
        if self.driver not in DRIVERS:
            raise ValueError(f"driver must be one of {DRIVERS}, got {self.driver!r}")
        for name in ("episodes", "workers", "envs"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive int, got {getattr(self, name)!r}")
        if not _is_int(self.seed) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}")
        if self.prompt_style not in PROMPT_STYLES:
            raise ValueError(f"prompt_style must be one of {PROMPT_STYLES}, got {self.prompt_style!r}")
        if self.emb_kind not in EMB_KINDS:
            raise ValueError(f"emb_kind must be one of {EMB_KINDS}, got {self.emb_kind!r}")
        if self.expert_policy not in EXPERT_POLICIES:
            raise ValueError(f"expert_policy must be one of {EXPERT_POLICIES}, got {self.expert_policy!r}")
        if self.embedded not in ("auto", "always", "never"):
            raise ValueError(f"embedded must be auto|always|never, got {self.embedded!r}")
        _positive_s("timeout_s", self.timeout_s)
        _positive_s("start_timeout_s", self.start_timeout_s)


MAX_AUTO_ENVS = 16
"""Most envs per worker chosen automatically (one batch of 16 256x256 images is 3 MB)."""


@dataclass(frozen=True)
class PipelineConfig:
    """The whole experiment on one machine: demonstrations, BC training, evaluation, report."""

    out: str = "runs/pipeline"
    """Run directory: recording, checkpoint, logs of every service, report."""

    model: str = "tiny-siglip"
    """Encoder model (tiny-siglip offline; google/siglip-so400m-patch14-384 is the paper's)."""

    profile: str = "paper"
    """Task profile."""

    train_episodes: int = 40
    """Expert demonstrations recorded for BC."""

    eval_episodes: int = 30
    """Evaluation episodes per policy (the same seeds for student and expert)."""

    train_seed: int = 0
    """Seed of the demonstration episodes."""

    eval_seed: int = 1000
    """Seed of the evaluation episodes (distinct from the training seed: unseen start poses)."""

    expert_policy: str = "ppo"
    """Expert giving the demonstrations: pursuit (analytic) | ppo."""

    expert_checkpoint: str = ""
    """PPO expert weights (expert_policy=ppo)."""

    workers: int = 2
    """Sim workers."""

    envs: int = 0
    """Envs per sim worker; 0: enough for every episode of a stage to run at once (at most MAX_AUTO_ENVS),
    which keeps batches full: a step's cost is mostly latency when few envs are active."""

    epochs: int = 30
    """BC training epochs."""

    controls: bool = True
    """Also train and evaluate the controls: text-only and image-only embeddings, colour-only prompts."""

    timeout_s: float = 1800.0
    """Per-stage limit for collecting or evaluating."""

    def __post_init__(self) -> None:
        if not _is_int(self.envs) or self.envs < 0:
            raise ValueError(f"envs must be an int >= 0 (0: automatic), got {self.envs!r}")
        for name in ("train_episodes", "eval_episodes", "workers", "epochs"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive int, got {getattr(self, name)!r}")
        for name in ("train_seed", "eval_seed"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be a non-negative int, got {getattr(self, name)!r}")
        if self.train_seed == self.eval_seed:
            raise ValueError(f"eval_seed must differ from train_seed (unseen episodes), got {self.eval_seed!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}")
        if self.expert_policy not in EXPERT_POLICIES:
            raise ValueError(f"expert_policy must be one of {EXPERT_POLICIES}, got {self.expert_policy!r}")
        if not self.out:
            raise ValueError("out must name a run directory, got ''")
        _positive_s("timeout_s", self.timeout_s)

    def envs_for(self, episodes: int) -> int:
        """Envs per worker for a stage of ``episodes`` episodes."""
        if self.envs:
            return self.envs
        return max(1, min(MAX_AUTO_ENVS, -(-episodes // self.workers)))
