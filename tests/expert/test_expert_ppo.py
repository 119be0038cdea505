"""PPO expert: a short real training run raises the mean return; checkpoints load to the same actions; the
checkpoints kept in the repository meet the acceptance figures on 200 seeded episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from vlnav.common import task as task_mod
from vlnav.common.env import VecEnv
from vlnav.services.cli import app
from vlnav.services.experiments import expert_eval as evaluate
from vlnav.services.expert import features
from vlnav.services.expert.config import ExpertEvalConfig, default_checkpoint
from vlnav.services.expert.ppo import PPOExpert, load_sidecar


def _states(profile: str, n: int = 16) -> np.ndarray:
    with VecEnv(task_mod.get_profile(profile), n, obs_mode="state") as env:
        for i in range(n):
            env.reset(i, 3, i)
        env.step(np.tile([0.4, 0.9], (n, 1)))  # moving robots: non-zero speeds and yaw rates
        return env.observe().state


def _mean_return(checkpoint: Path) -> float:
    cfg = ExpertEvalConfig(profile="paper", checkpoint=checkpoint, episodes=16, spawn="train", seed=5)
    return evaluate.summarise(evaluate.run_in_process(cfg))["mean_return"]


def _train(out: Path, timesteps: int) -> None:
    result = CliRunner().invoke(
        app,
        [
            "expert",
            "train",
            "--profile",
            "paper",
            "--timesteps",
            str(timesteps),
            "--out",
            str(out),
            "--log-level",
            "warning",
        ],
    )
    assert result.exit_code == 0, result.output


def test_short_training_raises_mean_return(tmp_path: Path) -> None:
    _train(tmp_path / "early.zip", 2048)  # one rollout, one update: close to the initial policy
    _train(tmp_path / "short.zip", 24576)
    for stem in ("early", "short"):
        for suffix in (".zip", ".json", "_curve.csv", "_curve.png"):
            path = tmp_path / (stem + suffix) if suffix.startswith(".") else tmp_path / f"{stem}{suffix}"
            assert path.is_file() and path.stat().st_size > 0, path
    meta = load_sidecar(tmp_path / "short.zip")
    assert meta["profile"] == "paper" and meta["train"]["timesteps"] == 24576
    assert (tmp_path / "short_curve.csv").read_text().startswith("timesteps,wall_s,episodes,mean_return")
    early, short = _mean_return(tmp_path / "early.zip"), _mean_return(tmp_path / "short.zip")
    assert short > early + 20.0, (early, short)


@pytest.mark.parametrize("profile", ["paper", "reference"])
def test_loaded_checkpoint_gives_same_actions(profile: str) -> None:
    from stable_baselines3 import PPO

    checkpoint = default_checkpoint(profile)
    states = _states(profile)
    task = task_mod.get_profile(profile)
    a, b = PPOExpert(checkpoint, task), PPOExpert(checkpoint, task)
    np.testing.assert_array_equal(a.act(states), b.act(states))
    # The deterministic action is the mean of the executed (clipped) action: check it against SB3's own
    # sampling of the same checkpoint.
    sb3 = PPO.load(checkpoint, device="cpu")
    x = np.repeat(features.features(states, task), 4000, axis=0)
    sampled_sb3, _ = sb3.predict(x, deterministic=False)
    mc = np.clip(sampled_sb3, -1, 1).reshape(len(states), 4000, 2).mean(axis=1)
    np.testing.assert_allclose(a.act(states), mc, atol=0.03)
    s1 = PPOExpert(checkpoint, task, sample=True, sample_seed=4)
    s2 = PPOExpert(checkpoint, task, sample=True, sample_seed=4)
    sampled = s1.act(states)
    np.testing.assert_array_equal(sampled, s2.act(states))
    assert not np.allclose(sampled, a.act(states))  # sampling adds noise around the mean


def test_checkpoint_refused_for_other_features(tmp_path: Path) -> None:
    src = default_checkpoint("paper")
    (tmp_path / "x.zip").write_bytes(src.read_bytes())
    meta = json.loads(src.with_suffix(".json").read_text())
    (tmp_path / "x.json").write_text(json.dumps({**meta, "feature_version": -1}))
    with pytest.raises(ValueError, match="feature version"):
        PPOExpert(tmp_path / "x.zip", task_mod.get_profile("paper"))


@pytest.mark.parametrize("profile", ["paper", "reference"])
def test_repository_checkpoint_meets_acceptance(profile: str) -> None:
    summary = evaluate.summarise(evaluate.run_in_process(ExpertEvalConfig(profile=profile, policy="ppo", episodes=200)))
    assert summary["success_rate"] >= 0.99, summary
    assert summary["max_steps"] < task_mod.get_profile(profile).max_steps


def test_sampled_actions_repeat_for_the_same_seed_episode_and_step() -> None:
    from vlnav.services.expert.policies import make
    from vlnav.services.expert.ppo import row_noise

    task = task_mod.get_profile("paper")
    with VecEnv(task, 4, obs_mode="state") as env:
        for i in range(4):
            env.reset(i, 0, i)
        state = env.observe().state
    rows = np.array([[0, 0], [1, 0], [2, 5], [3, 9]])
    a = make("ppo", "paper", sample=True, sample_seed=7)
    b = make("ppo", "paper", sample=True, sample_seed=7)
    first = a.act(state, rows)
    np.testing.assert_array_equal(first, b.act(state, rows))  # another actor, the same draws
    # Rows in another batch (another order, a batch of one) keep their draws; the network's forward may round
    # its last bit differently for another batch shape (the deterministic mode's business, not the draw's).
    np.testing.assert_array_equal(row_noise(7, rows, 2)[[3, 0]], row_noise(7, rows[[3, 0]], 2))
    np.testing.assert_allclose(first[[3, 0]], a.act(state[[3, 0]], rows[[3, 0]]), atol=1e-6)
    np.testing.assert_allclose(first[2:3], a.act(state[2:3], rows[2:3]), atol=1e-6)
    assert not np.array_equal(first, make("ppo", "paper", sample=True, sample_seed=8).act(state, rows))
    assert not np.array_equal(first, make("ppo", "paper").act(state, rows))  # the mean is not a draw
