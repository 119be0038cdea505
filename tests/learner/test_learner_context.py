"""Students with memory (services/learner/context.py): training rows stack each embedding with the K - 1
before it in its episode; the student's per-env memory builds the same rows from the embedding stream, resets
at an episode start, and is not advanced by a batch answered twice."""

from __future__ import annotations

import numpy as np
import pytest

from vlnav.services.learner.checkpoint import load_checkpoint, save_checkpoint
from vlnav.services.learner.config import OfflineConfig
from vlnav.services.learner.context import Memory, stack
from vlnav.services.learner.data import episode_ids
from vlnav.services.learner.model import BCPolicy


def _episodes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two episodes (ids 5 and 9) of 4 and 3 steps, one-hot-ish embeddings that name their row."""
    episodes = np.array([5, 5, 5, 5, 9, 9, 9])
    steps = np.array([0, 1, 2, 3, 0, 1, 2])
    x = np.arange(7, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    return x, episodes, steps


def test_training_rows_stack_the_episode_newest_first_and_pad_with_its_first_embedding() -> None:
    x, episodes, _ = _episodes()
    rows = stack(x, episodes, 3)
    assert rows.shape == (7, 6)
    assert rows[:, ::2].tolist() == [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 2, 1], [4, 4, 4], [5, 4, 4], [6, 5, 4]]
    assert stack(x, episodes, 1) is x


def test_the_students_memory_builds_the_training_rows_from_the_stream() -> None:
    x, episodes, steps = _episodes()
    memory = Memory(3)
    # Two envs interleaved the way a worker batches them: env 0 runs episode 5, env 1 episode 9.
    got = {}
    for t in range(4):
        rows = [(0, 5, t, t)] + ([(1, 9, t, 4 + t)] if t < 3 else [])
        env_ids = np.array([r[0] for r in rows])
        out = memory.rows(
            "sim0", env_ids, np.array([r[1] for r in rows]), np.array([r[2] for r in rows]), x[[r[3] for r in rows]]
        )
        if t == 2:  # the sim re-published this batch: answered again, the memory stays where it was
            again = memory.rows(
                "sim0", env_ids, np.array([r[1] for r in rows]), np.array([r[2] for r in rows]), x[[r[3] for r in rows]]
            )
            assert np.array_equal(again, out)
        for (_env, _ep, _step, i), row in zip(rows, out, strict=True):
            got[i] = row
    want = stack(x, episodes, 3)
    assert np.array_equal(np.stack([got[i] for i in range(7)]), want)
    # A new episode in an env starts its memory afresh.
    fresh = memory.rows("sim0", np.array([0]), np.array([11]), np.array([0]), x[[6]])
    assert fresh[0, ::2].tolist() == [6, 6, 6]


def test_a_checkpoint_keeps_its_context_and_old_ones_read_as_one(tmp_path) -> None:
    model = BCPolicy(4, (8,), context=3)
    meta = {
        "model": "tiny-siglip",
        "embedding_kind": "joint",
        "profile": "paper",
        "prompt_style": "spatial",
        "policy_version": 0,
        "vlnav_version": "test",
        "training_data": {},
    }
    save_checkpoint(tmp_path / "ck", model, meta)
    loaded, config = load_checkpoint(tmp_path / "ck")
    assert loaded.context == 3 and loaded.width == 12 and config["embedding_dim"] == 4 and config["context"] == 3
    assert loaded.act(np.zeros((2, 12), np.float32)).shape == (2, 2)
    with pytest.raises(ValueError, match=r"shape \[N, 12\]"):
        loaded.act(np.zeros((2, 4), np.float32))
    # A checkpoint written before students had memory has no context: it reads as 1.
    config_file = tmp_path / "ck" / "config.json"
    text = config_file.read_text()
    config_file.write_text(
        text.replace('"context": 3, ', "").replace('"context": 3,', "").replace(', "context": 3', "")
    )
    with pytest.raises(Exception, match="shape"):  # its 12-wide weights no longer fit a context of 1
        load_checkpoint(tmp_path / "ck")
    with pytest.raises(ValueError, match="context must be an int in \\[1, 64\\], got 0"):
        OfflineConfig(data=(tmp_path,), out=tmp_path / "x", context=0)


def test_episode_ids_are_unique_across_runs_and_unchanged_for_one_run() -> None:
    one = episode_ids(np.array(["a", "a"], dtype=object), np.array([0, 1]))
    assert one.tolist() == [0, 1]
    two = episode_ids(np.array(["b", "a", "b"], dtype=object), np.array([0, 0, 1]))
    assert len(set(two.tolist())) == 3 and two[1] == 0
