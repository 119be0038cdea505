"""PPO expert: training with stable-baselines3 on the state-only env, and a loaded policy that acts.

A checkpoint is SB3's zip (weights of the policy and value MLPs, about 100 kB) plus a JSON sidecar
``<name>.json`` with the profile, the feature version and the training settings; the sidecar is checked at
load so a checkpoint made for other features is refused rather than driving the robot wrongly.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from vlnav.common.errors import UserError
from vlnav.common.fixed_calls import in_fixed_calls
from vlnav.common.task import Task
from vlnav.common.vocab import Outcome
from vlnav.services.expert import features as feat
from vlnav.services.expert.config import TrainConfig

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

ProgressFn = Callable[[int, int, dict[str, Any]], None]
"""Called after every rollout with (timesteps done, timesteps total, latest learning-curve row)."""

CURVE_FIELDS = ("timesteps", "wall_s", "episodes", "mean_return", "mean_steps", "success_rate")
POLICY_CALL_ROWS = 32
"""Rows of every policy call (padded): a row's action must not depend on how many envs shared its batch."""
_WINDOW = 100  # episodes averaged in each learning-curve row


class CheckpointError(UserError):
    """A PPO checkpoint that is missing or was not made for this code (features, sidecar)."""


def sidecar_path(checkpoint: Path) -> Path:
    return Path(checkpoint).with_suffix(".json")


def train(cfg: TrainConfig, progress: ProgressFn | None = None) -> dict[str, Any]:
    """Train PPO, write the checkpoint, its sidecar and the learning curve; returns the sidecar dict."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from vlnav.common import task as task_mod
    from vlnav.services.expert.sb3_env import StateVecEnv

    torch.set_num_threads(cfg.torch_threads)
    task = task_mod.get_profile(cfg.profile)
    env = StateVecEnv(task, cfg.num_envs, seed=cfg.seed)
    # Reward scaling only (no observation statistics): the features are already scaled, so the policy in
    # the checkpoint needs nothing but itself at inference.
    venv = VecNormalize(env, norm_obs=False, norm_reward=True, gamma=cfg.gamma)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=cfg.n_steps,
        batch_size=cfg.batch_size,
        n_epochs=cfg.n_epochs,
        learning_rate=cfg.learning_rate,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        seed=cfg.seed,
        device="cpu",
        verbose=0,
        policy_kwargs={"net_arch": {"pi": list(cfg.hidden_units), "vf": list(cfg.hidden_units)}},
        # SB3's own TensorBoard output (losses, KL, entropy, scaled rewards) plus the task's curve below.
        tensorboard_log=str(cfg.tensorboard) if cfg.tensorboard is not None else None,
    )
    curve: list[dict[str, Any]] = []
    t0 = time.monotonic()

    class _Curve(BaseCallback):
        """Learning curve from the raw task returns (not the scaled rewards PPO sees)."""

        def __init__(self) -> None:
            super().__init__()
            self.returns: deque[float] = deque(maxlen=_WINDOW)
            self.lengths: deque[int] = deque(maxlen=_WINDOW)
            self.successes: deque[bool] = deque(maxlen=_WINDOW)
            self.episodes = 0

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "outcome" in info:
                    self.returns.append(float(info["episode"]["r"]))
                    self.lengths.append(int(info["episode"]["l"]))
                    self.successes.append(info["outcome"] == Outcome.SUCCESS)
                    self.episodes += 1
            return True

        def _on_rollout_end(self) -> None:
            if not self.returns:
                return
            row = {
                "timesteps": int(self.num_timesteps),
                "wall_s": round(time.monotonic() - t0, 2),
                "episodes": self.episodes,
                "mean_return": float(np.mean(self.returns)),
                "mean_steps": float(np.mean(self.lengths)),
                "success_rate": float(np.mean(self.successes)),
            }
            curve.append(row)
            log.debug("ppo %s", row)
            for name in ("mean_return", "mean_steps", "success_rate"):
                self.logger.record(f"task/{name}", row[name])  # written with SB3's scalars of this rollout
            if progress is not None:
                progress(int(self.num_timesteps), cfg.timesteps, row)

    if cfg.tensorboard is not None:
        _require_tensorboard()
    try:
        model.learn(total_timesteps=cfg.timesteps, callback=_Curve(), tb_log_name=f"ppo_{cfg.profile}")
    finally:
        venv.close()
    assert cfg.out is not None  # TrainConfig.__post_init__ fills the profile's default
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    meta = {
        "format": "vlnav-expert-ppo",
        "feature_version": feat.FEATURE_VERSION,
        "features": list(feat.FEATURE_NAMES),
        "profile": cfg.profile,
        "train": {k: (Path(v).name if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()},
        "wall_s": round(time.monotonic() - t0, 1),
        "final": curve[-1] if curve else None,
    }
    sidecar_path(out).write_text(json.dumps(meta, indent=2) + "\n")
    write_curve(curve, out.with_name(out.stem + "_curve.csv"), out.with_name(out.stem + "_curve.png"))
    log.info("ppo checkpoint %s written (%d timesteps, %.0f s)", out, cfg.timesteps, meta["wall_s"])
    return {**meta, "curve": curve}


def _require_tensorboard() -> None:
    try:
        import tensorboard  # noqa: F401  # SB3 writes through torch.utils.tensorboard, which needs it
    except ImportError as exc:
        raise UserError(
            f"--tensorboard needs the tensorboard package ({exc}): pip install 'vlnav[tensorboard]'"
        ) from None


def write_curve(curve: list[dict[str, Any]], csv_path: Path, png_path: Path | None) -> None:
    """The learning curve as CSV, and as a PNG (return and success rate over timesteps)."""
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
        writer.writeheader()
        writer.writerows(curve)
    if png_path is None or not curve:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ts = [r["timesteps"] for r in curve]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot(ts, [r["mean_return"] for r in curve], color="tab:blue", label="mean return")
    ax.set_xlabel("timesteps")
    ax.set_ylabel(f"mean return (last {_WINDOW} episodes)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(ts, [r["success_rate"] for r in curve], color="tab:green", label="success rate")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("success rate", color="tab:green")
    ax.set_title("PPO expert learning curve")
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


class PPOExpert:
    """A trained PPO policy: ``act(state)`` -> float32 [n, 2] wheel commands in [-1, 1].

    ``task`` is the profile of the observations (the features use its sphere layout and success radius).
    Deterministic unless ``sample``: the mean of the action the robot executes, E[clip(a, -1, 1)] under the
    policy's Gaussian (see :func:`clipped_mean`). A sampled action's noise is drawn from
    ``numpy.random.default_rng([sample_seed, episode, step])`` for each row when the rows are known (the
    expert actor passes them), so a run repeats however its batches were formed; without them, from one torch
    generator seeded with ``sample_seed``.
    """

    name = "ppo"

    def __init__(self, checkpoint: Path, task: Task, sample: bool = False, sample_seed: int = 0) -> None:
        import torch
        from stable_baselines3 import PPO

        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise CheckpointError(f"PPO checkpoint not found: {str(checkpoint)!r}")
        self.meta = load_sidecar(checkpoint)
        self.checkpoint = checkpoint
        self.task = task
        self.sample = sample
        self._torch = torch
        self.model = PPO.load(checkpoint, device="cpu")
        if tuple(self.model.observation_space.shape or ()) != (feat.feature_dim,):
            raise CheckpointError(
                f"checkpoint {str(checkpoint)!r} expects observations of shape "
                f"{self.model.observation_space.shape}, features have ({feat.feature_dim},)"
            )
        self.model.policy.set_training_mode(False)
        self.sample_seed = int(sample_seed)
        self._gen = torch.Generator().manual_seed(self.sample_seed)

    def _moments(self, x: Any) -> Any:
        """[n, 4]: the policy Gaussian's mean and std of each wheel."""
        # SB3 types .distribution for every action space (a list for MultiCategorical); the wheels' Box space
        # gives a DiagGaussianDistribution, whose distribution is a Normal.
        d = cast("torch.distributions.Normal", self.model.policy.get_distribution(x).distribution)
        return self._torch.cat([d.mean, d.stddev], dim=1)

    def act(self, state: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        x = self._torch.as_tensor(feat.features(state, self.task))
        with self._torch.no_grad():
            # Calls of one shape: a row's action must not depend on how many envs shared its batch.
            mean, std = in_fixed_calls(x, POLICY_CALL_ROWS, self._moments).chunk(2, dim=1)
            dist = self._torch.distributions.Normal(mean, std)  # over the 2 wheels
            if self.sample:
                noise = (
                    self._torch.randn(dist.mean.shape, generator=self._gen)
                    if rows is None
                    else (
                        self._torch.as_tensor(
                            row_noise(self.sample_seed, rows, dist.mean.shape[1]), dtype=dist.mean.dtype
                        )
                    )
                )
                a = dist.mean + dist.stddev * noise
            else:
                a = clipped_mean(dist.mean.double(), dist.stddev.double())
        return np.clip(a.numpy(), -1.0, 1.0).astype(np.float32)


def row_noise(seed: int, rows: np.ndarray, dim: int) -> np.ndarray:
    """Standard normal noise [n, dim], row i drawn from ``default_rng([seed, episode_i, step_i])``."""
    rows = np.asarray(rows, dtype=np.int64).reshape(-1, 2)
    return np.stack([np.random.default_rng([seed, int(e), int(s)]).standard_normal(dim) for e, s in rows])


def clipped_mean(mu: Any, sigma: Any) -> Any:
    """E[clip(X, -1, 1)] for X ~ N(mu, sigma) (torch tensors), elementwise.

    PPO learns with sampled actions that the env clips to [-1, 1]; its Gaussian stays wide (std about 0.55
    after training) and its mean often lies beyond the bounds, so clip(mean) is not what the policy was
    optimised for: on the ``reference`` profile clip(mean) reached 90 % of targets where sampled actions
    reached 100 %. The mean of the clipped distribution is the deterministic action that matches what was
    learned (100 % on the same episodes).
    """
    import torch

    normal = torch.distributions.Normal(torch.zeros_like(mu), torch.ones_like(mu))
    a, b = (-1.0 - mu) / sigma, (1.0 - mu) / sigma
    cdf_a, cdf_b = normal.cdf(a), normal.cdf(b)
    pdf_a, pdf_b = normal.log_prob(a).exp(), normal.log_prob(b).exp()
    return -cdf_a + (1.0 - cdf_b) + mu * (cdf_b - cdf_a) + sigma * (pdf_a - pdf_b)


def load_sidecar(checkpoint: Path) -> dict[str, Any]:
    """The checkpoint's JSON sidecar; CheckpointError if it is missing or made for other features."""
    path = sidecar_path(checkpoint)
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(
            f"checkpoint {str(checkpoint)!r} has no sidecar {str(path)!r}; train it with `vlnav expert train`"
        ) from None
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"sidecar {str(path)!r} is not JSON: {exc}") from None
    if meta.get("format") != "vlnav-expert-ppo" or meta.get("feature_version") != feat.FEATURE_VERSION:
        raise CheckpointError(
            f"checkpoint {str(checkpoint)!r} was made for feature version "
            f"{meta.get('feature_version')!r}, this code uses {feat.FEATURE_VERSION}"
        )
    return meta
