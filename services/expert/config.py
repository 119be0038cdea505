"""Settings of the expert: PPO training, the expert actor service, and expert evaluation."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from common import keys, task as task_mod

POLICIES = ("ppo", "pursuit")
SPAWNS = ("eval", "train")
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
"""Where the PPO checkpoints kept in the repository live (one per task profile)."""


def default_checkpoint(profile: str) -> Path:
    """The repository's PPO checkpoint for ``profile`` (may not exist for a new profile)."""
    return CHECKPOINT_DIR / f"ppo_{profile}.zip"


def _check_profile(profile: str) -> None:
    if profile not in task_mod.PROFILES:
        raise ValueError(f"profile must be one of {sorted(task_mod.PROFILES)}, got {profile!r}")


def _check_positive_int(name: str, value: object) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


@dataclass(frozen=True)
class TrainConfig:
    """PPO on the state-only vectorised env (stable-baselines3). The defaults take about 1.5 minutes on two
    idle CPU cores (7 on a loaded one): the paper profile reaches every target with sampled actions after
    about 100k steps, the reference profile (wrong spheres close by) needs the full 300k."""

    profile: str = "paper"
    """Task profile trained on (training spawn ranges)."""
    out: Path = field(default_factory=lambda: default_checkpoint("paper"))
    """Checkpoint file written (SB3 zip); a JSON sidecar, a learning curve CSV and PNG go next to it."""
    timesteps: int = 300_000
    """Environment steps in total (all envs together)."""
    num_envs: int = 8
    """Robots stepped together (one process, state mode: no rendering)."""
    seed: int = 1000
    """Seed of the training episodes and of the network; differs from evaluation seeds (0 by default)."""
    n_steps: int = 256
    """Rollout length per env between updates."""
    batch_size: int = 256
    """Minibatch size of each gradient step."""
    n_epochs: int = 10
    """Passes over each rollout."""
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    hidden_units: tuple[int, ...] = (64, 64)
    """Hidden layers of the (separate) policy and value MLPs, tanh."""
    torch_threads: int = 1
    """Torch CPU threads: a tiny MLP gains nothing from more, and the machine is shared."""

    def __post_init__(self) -> None:
        _check_profile(self.profile)
        for name in ("timesteps", "num_envs", "n_steps", "batch_size", "n_epochs", "torch_threads"):
            _check_positive_int(name, getattr(self, name))
        if self.batch_size > self.n_steps * self.num_envs:
            raise ValueError(f"batch_size must be <= n_steps * num_envs ({self.n_steps * self.num_envs}), "
                             f"got {self.batch_size!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        for name in ("learning_rate", "clip_range"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {value!r}")
        if not self.ent_coef >= 0.0:
            raise ValueError(f"ent_coef must be >= 0, got {self.ent_coef!r}")
        if not self.hidden_units or not all(isinstance(u, int) and u > 0 for u in self.hidden_units):
            raise ValueError(f"hidden_units must be positive ints, got {self.hidden_units!r}")
        if Path(self.out).suffix != ".zip":
            raise ValueError(f"out must be a .zip file (stable-baselines3 format), got {str(self.out)!r}")


@dataclass(frozen=True)
class ServeConfig:
    """The expert actor: answers every observation batch that carries privileged state."""

    run: str = "default"
    """Run name: subscribes vlnav/<run>/obs/*/*, publishes vlnav/<run>/act/expert/<worker>."""
    policy: str = "ppo"
    """ppo | pursuit."""
    checkpoint: Path | None = None
    """PPO checkpoint used for every batch; None = the repository's checkpoint of each batch's profile."""
    sample: bool = False
    """Sample actions from the PPO Gaussian (what the authors recorded) instead of its mean."""
    sample_seed: int = 0
    """Seed of the sampling noise (only with ``sample``)."""
    ident: str = "expert-0"
    """Id of this replica in its liveliness token."""
    inbox_size: int = 64
    """Observation batches queued before zenoh's delivery is held back (backpressure, nothing dropped)."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run name")
        keys.chunk(self.ident, "service id")
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.checkpoint is not None and self.policy != "ppo":
            raise ValueError(f"checkpoint only applies to policy 'ppo', got policy {self.policy!r}")
        if self.sample and self.policy != "ppo":
            raise ValueError(f"sample only applies to policy 'ppo' (pursuit is deterministic), got {self.policy!r}")
        if self.checkpoint is not None and not Path(self.checkpoint).is_file():
            raise ValueError(f"checkpoint file not found: {str(self.checkpoint)!r}")
        _check_positive_int("inbox_size", self.inbox_size)


@dataclass(frozen=True)
class EvalConfig:
    """Seeded episodes driven by one expert, in-process (VecEnv) or through sim worker + actor over zenoh."""

    profile: str = "paper"
    policy: str = "ppo"
    checkpoint: Path | None = None
    """PPO checkpoint; None = the repository's one for ``profile``."""
    episodes: int = 200
    seed: int = 0
    """Run seed: with the episode index it fixes start pose and target (common.task.episode_spec)."""
    num_envs: int = 8
    spawn: str = "eval"
    """eval = the authors' evaluation spawn ranges (Task.for_evaluation), train = the training ranges."""
    sample: bool = False

    def __post_init__(self) -> None:
        _check_profile(self.profile)
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.spawn not in SPAWNS:
            raise ValueError(f"spawn must be one of {SPAWNS}, got {self.spawn!r}")
        _check_positive_int("episodes", self.episodes)
        _check_positive_int("num_envs", self.num_envs)
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        if self.checkpoint is not None and not Path(self.checkpoint).is_file():
            raise ValueError(f"checkpoint file not found: {str(self.checkpoint)!r}")

    def task(self) -> task_mod.Task:
        task = task_mod.get_profile(self.profile)
        return task.for_evaluation() if self.spawn == "eval" else task
