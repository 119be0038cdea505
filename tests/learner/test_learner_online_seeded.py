"""The online learner seeded from what DAgger has so far (online DAgger, services/experiments/dagger.py): started from
a checkpoint it acts as that checkpoint until it trains, keeps its architecture, encoder and task facts, and
refuses another stream; prefilled rows fill the buffer but give training budget only to a learner that starts
from random weights; `seed_trainer` reads both from a LearnerConfig."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlnav.services.bench.learner import synthetic
from vlnav.services.learner import service
from vlnav.services.learner.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from vlnav.services.learner.config import LearnerConfig
from vlnav.services.learner.data import DataError
from vlnav.services.learner.model import BCPolicy
from vlnav.services.learner.online import OnlineTrainer

META = {
    "model": "m",
    "embedding_kind": "joint",
    "profile": "paper",
    "prompt_style": "spatial",
    "instruction_update": "episode",
    "policy_version": 0,
    "vlnav_version": "test",
    "training_data": {},
}


def _checkpoint(tmp_path, dim=8, context=1):
    torch.manual_seed(3)
    model = BCPolicy(dim, (16,), context=context)
    model.fit_standardizer(np.random.default_rng(0).normal(2.0, 3.0, (100, dim * context)).astype(np.float32))
    return save_checkpoint(tmp_path / f"ck{context}", model, META)


def test_a_learner_started_from_a_checkpoint_acts_as_it_until_it_trains(tmp_path) -> None:
    path = _checkpoint(tmp_path)
    model, meta = load_checkpoint(path)
    X, Y, episodes = synthetic(600, 8, seed=1, steps_per_episode=30)
    cfg = LearnerConfig(run="r", hidden_sizes=(256, 256), min_samples=1, batch_size=32, steps_per_sample=2)
    trainer = OnlineTrainer(cfg)
    trainer.initialise(*load_checkpoint(path), str(path))
    assert trainer.prefill(X, Y, episodes, "m", "joint") == 600
    assert trainer.steps_budget() == 0 and not trainer.can_step()  # its rows were learnt by the checkpoint
    policy, snap = trainer.snapshot(final=True)  # the refit standardiser is compensated: the same function
    assert policy.hidden_sizes == (16,) and snap["instruction_update"] == "episode"
    assert np.allclose(policy.act(X[:50]), model.act(X[:50]), atol=1e-5)
    assert snap["training_data"]["prefilled_rows"] == 600 and snap["training_data"]["rows_received"] == 0
    with pytest.raises(ValueError, match="dim 4"):
        trainer.prefill(X[:, :4], Y, episodes, "m", "joint")
    with pytest.raises(CheckpointError, match="context 2"):
        ctx2 = LearnerConfig(run="r", init_checkpoint=_checkpoint(tmp_path, context=2))
        service.seed_trainer(ctx2, OnlineTrainer(ctx2))


def test_prefilled_rows_give_budget_only_from_random_weights() -> None:
    X, Y, episodes = synthetic(640, 8, seed=2, steps_per_episode=32)
    cfg = LearnerConfig(run="r", hidden_sizes=(16,), min_samples=1, batch_size=32, steps_per_sample=1)
    trainer = OnlineTrainer(cfg)
    trainer.prefill(X, Y, episodes, "m", "joint")
    train_rows = trainer.train_buf.size
    assert trainer.val_buf.size == 640 - train_rows > 0  # held-out episodes stay held out
    assert trainer.steps_budget() == -(-train_rows // 32) and trainer.can_step()


def test_seed_trainer_reads_the_checkpoint_and_the_recordings_named(tmp_path) -> None:
    path = _checkpoint(tmp_path)
    X, Y, episodes = synthetic(300, 8, seed=4, steps_per_episode=30)
    np.savez(tmp_path / "rows.npz", emb=X, actions=Y, episodes=episodes, model="m", embedding_kind="joint")
    trainer = OnlineTrainer(cfg := LearnerConfig(run="r", init_checkpoint=path, prefill=(tmp_path / "rows.npz",)))
    service.seed_trainer(cfg, trainer)
    assert (trainer.initialised_from, trainer.prefilled_rows, trainer.stream.model) == (str(path), 300, "m")
    other = save_checkpoint(tmp_path / "ck-other", BCPolicy(4, (16,)), META)
    with pytest.raises(DataError, match="dim 8"):
        bad = LearnerConfig(run="r", init_checkpoint=other, prefill=(tmp_path / "rows.npz",))
        service.seed_trainer(bad, OnlineTrainer(bad))
