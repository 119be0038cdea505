"""Settings of the expert, one config per command: PPO training (`vlnav expert train`), the expert actor
(`vlnav expert serve`) and expert evaluation (`vlnav expert evaluate`, run by services.stack)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from vlnav.common import keys
from vlnav.common import task as task_mod
from vlnav.common.config import opt

POLICIES = ("ppo", "pursuit")
SPAWNS = ("eval", "train")
PROFILES = tuple(sorted(task_mod.PROFILES))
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


def _check_seed(name: str, value: object) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{name} must be a non-negative int, got {value!r}")


def _check_expert(policy: str, checkpoint: Path | None) -> None:
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise ValueError(f"checkpoint file not found: {str(checkpoint)!r}")


# Options every expert command spells the same way (the glossary's --profile, --num-envs).
_PROFILE = opt(aliases=("--task-profile",), choices=PROFILES)
_NUM_ENVS = opt(aliases=("--envs",))
_POLICY = opt(choices=POLICIES)


# PPO runs on the state-only vectorised env. The defaults take about 1.5 minutes on two idle CPU cores (7 on a
# loaded one): the paper profile reaches every target with sampled actions after about 100k steps, the
# reference profile (wrong spheres close by) needs the full 300k.
@dataclass(frozen=True)
class TrainConfig:
    """Train the PPO expert (stable-baselines3) on privileged state; writes checkpoint, sidecar and curve."""

    profile: str = field(default="paper", metadata=_PROFILE)
    """Task profile trained on (training spawn ranges)."""
    out: Path | None = None
    """Checkpoint file written (SB3 zip); a JSON sidecar, a learning curve CSV and PNG go next to it.
    Default: the repository's checkpoint of the profile, services/expert/checkpoints/ppo_<profile>.zip."""
    timesteps: int = 300_000
    """Environment steps in total (all envs together)."""
    num_envs: int = field(default=8, metadata=_NUM_ENVS)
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
    """Adam step size."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda of the advantage estimates."""
    clip_range: float = 0.2
    """PPO's policy ratio clip."""
    ent_coef: float = 0.0
    """Entropy bonus weight."""
    hidden_units: tuple[int, ...] = (64, 64)
    """Hidden layers of the (separate) policy and value MLPs, tanh (repeatable: one option per layer)."""
    torch_threads: int = 1
    """Torch CPU threads: a tiny MLP gains nothing from more, and the machine is shared."""
    tensorboard: Path | None = None
    """Also log the training curves (SB3's losses and the task's return, steps and success rate per rollout) to
    TensorBoard event files under this directory (needs the `tensorboard` package: pip install
    vlnav[tensorboard])."""

    def __post_init__(self) -> None:
        _check_profile(self.profile)
        if self.tensorboard is not None:
            object.__setattr__(self, "tensorboard", Path(self.tensorboard))
        if self.out is None:  # frozen: the profile's default is only known here
            object.__setattr__(self, "out", default_checkpoint(self.profile))
        for name in ("timesteps", "num_envs", "n_steps", "batch_size", "n_epochs", "torch_threads"):
            _check_positive_int(name, getattr(self, name))
        if self.batch_size > self.n_steps * self.num_envs:
            raise ValueError(
                f"batch_size must be <= n_steps * num_envs ({self.n_steps * self.num_envs}), got {self.batch_size!r}"
            )
        _check_seed("seed", self.seed)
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
        assert self.out is not None  # set above when not given
        if Path(self.out).suffix != ".zip":
            raise ValueError(f"out must be a .zip file (stable-baselines3 format), got {str(self.out)!r}")


@dataclass(frozen=True)
class ServeConfig:
    """Expert actor: answer every observation batch with privileged state by an expert action batch."""

    run: str = "default"
    """Run name: subscribes vlnav/<run>/obs/*/*, publishes vlnav/<run>/act/expert/<worker>."""
    policy: str = field(default="ppo", metadata=_POLICY)
    """The expert that answers."""
    checkpoint: Path | None = None
    """PPO checkpoint (.zip with its .json sidecar) used for every batch; default: the repository's
    checkpoint of each batch's profile (services/expert/checkpoints/ppo_<profile>.zip)."""
    sample: bool = False
    """Sample PPO actions (what the authors recorded) instead of the mean."""
    sample_seed: int = 0
    """Seed of the sampling noise (only with --sample)."""
    ident: str = field(default="expert-0", metadata=opt(flag="--id"))
    """Id of this replica on the bus (its liveliness token)."""
    inbox_size: int = 64
    """Observation batches queued before zenoh's delivery is held back (backpressure, nothing dropped)."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run name")
        keys.chunk(self.ident, "service id")
        _check_expert(self.policy, self.checkpoint)
        if self.checkpoint is not None and self.policy != "ppo":
            raise ValueError(f"checkpoint only applies to policy 'ppo', got policy {self.policy!r}")
        if self.sample and self.policy != "ppo":
            raise ValueError(f"sample only applies to policy 'ppo' (pursuit is deterministic), got {self.policy!r}")
        _check_positive_int("inbox_size", self.inbox_size)


@dataclass(frozen=True)
class ExpertEvalConfig:
    """Success rate and mean/min/max steps of an expert on seeded episodes (beside the paper's expert)."""

    profile: str = field(default="paper", metadata=_PROFILE)
    """Task profile."""
    policy: str = field(default="ppo", metadata=_POLICY)
    """The expert evaluated."""
    checkpoint: Path | None = None
    """PPO checkpoint; default: the repository's one for the profile."""
    episodes: int = 200
    """Seeded episodes."""
    seed: int = 0
    """Run seed: with the episode index it fixes start pose and target (common.task.episode_spec)."""
    num_envs: int = field(default=8, metadata=_NUM_ENVS)
    """Envs stepped together."""
    spawn: str = field(default="eval", metadata=opt(choices=SPAWNS))
    """eval = the authors' evaluation spawn ranges (Task.for_evaluation), train = the training ranges."""
    sample: bool = False
    """Sampled PPO actions instead of the mean."""
    over_bus: bool = field(default=False, metadata=opt(flag="--bus"))
    """Drive a real `vlnav sim` worker by a `vlnav expert serve` process over zenoh instead of stepping the
    env in this process."""
    log_dir: Path = Path("runs/expert-eval")
    """Child process logs (--bus)."""
    json_out: Path | None = field(default=None, metadata=opt(flag="--json"))
    """Also write the result as JSON to this file."""

    def __post_init__(self) -> None:
        _check_profile(self.profile)
        if self.spawn not in SPAWNS:
            raise ValueError(f"spawn must be one of {SPAWNS}, got {self.spawn!r}")
        _check_positive_int("episodes", self.episodes)
        _check_positive_int("num_envs", self.num_envs)
        _check_seed("seed", self.seed)
        _check_expert(self.policy, self.checkpoint)

    def task(self) -> task_mod.Task:
        task = task_mod.get_profile(self.profile)
        return task.for_evaluation() if self.spawn == "eval" else task
