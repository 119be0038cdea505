"""The online learner: trainer logic in-process, then `learner serve` on a real bus fed by another process."""

from __future__ import annotations

import multiprocessing as mp
import threading
import time

import numpy as np

from vlnav.common import bus, keys
from vlnav.common.messages import EmbBatch, PolicyUpdate, decode
from vlnav.services.bench.learner import publish_stream, synthetic
from vlnav.services.learner import service
from vlnav.services.learner.checkpoint import from_policy_update, load_checkpoint
from vlnav.services.learner.config import LearnerConfig
from vlnav.services.learner.joiner import JoinedBatch
from vlnav.services.learner.online import OnlineTrainer, RingBuffer


def _batch(X, Y, episodes, rows, seq, model="m"):
    n = rows.stop - rows.start
    emb = EmbBatch(
        run="r",
        worker="w0",
        seq=seq,
        encoder="enc0",
        model=model,
        kind="joint",
        env_ids=np.arange(n),
        episodes=episodes[rows],
        episode_steps=np.zeros(n, np.int64),
        emb=X[rows],
        t_obs_ns=time.time_ns(),
    )
    return JoinedBatch(emb, Y[rows], t_act_ns=time.time_ns())


def test_ring_buffer_keeps_the_newest_rows():
    buf = RingBuffer(capacity=10, dim=2)
    for i in range(7):
        buf.add(np.full((3, 2), i, np.float32), np.zeros((3, 2), np.float32), np.full(3, i), t_ready_ns=i)
    assert buf.size == 10 and buf.added == 21
    assert sorted(buf.x[:, 0].tolist()) == [3, 4, 4, 4, 5, 5, 5, 6, 6, 6]
    assert buf.newest_ready_ns() == 6


def test_trainer_learns_holds_out_episodes_and_refuses_another_encoder():
    X, Y, episodes = synthetic(3000, 8, seed=5, steps_per_episode=30)
    cfg = LearnerConfig(run="r", min_samples=200, steps_per_sample=0, batch_size=64, hidden_sizes=(64, 64))
    trainer = OnlineTrainer(cfg)
    for seq, start in enumerate(range(0, 3000, 30)):
        trainer.add(_batch(X, Y, episodes, slice(start, start + 30), seq))
        for _ in range(15):
            if trainer.can_step():
                trainer.step()
    assert trainer.val_buf.size == 300 and np.all(trainer.val_buf.episodes[:300] % 10 == 0)
    assert not np.any(trainer.train_buf.episodes[: trainer.train_buf.size] % 10 == 0)
    policy, meta = trainer.snapshot()
    assert meta["policy_version"] == 1 and meta["model"] == "m"
    assert meta["training_data"]["val_loss"] < 0.3 * float(np.var(Y))
    assert trainer.add(_batch(X, Y, episodes, slice(0, 30), 999, model="other")) == 0
    assert trainer.rejected_rows == 30
    # the snapshot is a detached copy: more training does not change it
    before = policy.act(X[:5])
    trainer.step()
    assert np.array_equal(policy.act(X[:5]), before)


def test_budget_limits_steps_per_received_sample():
    X, Y, episodes = synthetic(1000, 4)
    trainer = OnlineTrainer(
        LearnerConfig(run="r", min_samples=100, steps_per_sample=2.0, batch_size=50, val_every_n_episodes=0)
    )
    trainer.add(_batch(X, Y, episodes, slice(0, 500), 0))
    while trainer.can_step():
        trainer.step()
    assert trainer.steps == 2 * 500 // 50


def test_serve_learns_from_a_stream_publishes_and_answers_late_joiners(tmp_path):
    run, dim = "learn-online", 8
    hub = bus.free_tcp_endpoint()
    cfg = LearnerConfig(
        run=run,
        min_samples=64,
        publish_every_steps=25,
        steps_per_sample=0,
        batch_size=64,
        hidden_sizes=(32, 32),
        idle_exit_s=2.0,
        out=tmp_path / "final",
    )
    stop = threading.Event()
    result = {}
    with bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        updates = bus.Inbox(session, keys.policy(run))
        thread = threading.Thread(target=lambda: result.update(r=service.run(cfg, bus.embedded_config(hub), stop)))
        thread.start()
        proc = mp.get_context("spawn").Process(target=publish_stream, args=(hub, run, dim, 2, 4, 20.0, 4.0))
        proc.start()
        try:
            first = updates.get(timeout=60)
            assert first is not None, "no policy update was published"
            # a late joiner asks the learner's queryable instead of waiting for the next publication
            replies = []
            for _ in range(3):  # a reply lost under heavy load should not fail the test; none in 3 should
                replies = [x.ok for x in session.get(keys.policy(run), timeout=5) if x.ok is not None]
                if replies:
                    break
            assert len(replies) == 1
            latest = decode(replies[0].payload.to_bytes(), expect=PolicyUpdate)
            assert latest.version >= decode(first.payload, expect=PolicyUpdate).version
            proc.join(timeout=60)
            thread.join(timeout=60)
        finally:
            stop.set()
            thread.join(timeout=30)
            if proc.is_alive():
                proc.terminate()
        received = []
        while (r := updates.get_nowait()) is not None:
            received.append(decode(r.payload, expect=PolicyUpdate))
        updates.close()
    r = result["r"]
    assert proc.exitcode == 0
    sent_rows = 2 * 4 * r.join["emb_received"] // 2
    assert r.join["joined_batches"] == r.join["emb_received"] == r.join["act_received"], (r.join, r.stats)
    assert r.join["missing_emb"] == r.join["missing_act"] == 0
    assert r.stats["rows_received"] == sent_rows
    assert r.published_versions == list(range(1, len(r.published_versions) + 1))
    assert [u.version for u in received][-1] == r.published_versions[-1]  # the final update arrived
    model, config = from_policy_update(received[-1])
    saved, saved_config = load_checkpoint(tmp_path / "final")
    assert saved_config["policy_version"] == config["policy_version"] == r.published_versions[-1]
    x = np.ones((2, dim), np.float32)
    assert np.array_equal(saved.act(x), model.act(x))
    assert r.stats["val_loss"] is not None and r.stats["join_lag_ms"]["n"] > 0


def test_rows_after_the_last_step_are_counted_by_the_final_checkpoint(tmp_path):
    """A validation episode streamed after the budget is spent gives no step; the final checkpoint still
    counts its rows (a final version with the same weights), so it says what the learner received."""
    from vlnav.common.messages import ActBatch
    from vlnav.services.bench import procs
    from vlnav.services.bench.learner import _emb_batch

    run, dim, envs = "learn-late-val", 4, 4
    hub = bus.free_tcp_endpoint()
    budget = {"min_samples": 4, "publish_every_steps": 1, "steps_per_sample": 1.0, "batch_size": 8}
    # Even episodes are validation episodes.
    cfg = LearnerConfig(run=run, val_every_n_episodes=2, hidden_sizes=(8,), out=tmp_path / "final", **budget)
    stop = threading.Event()
    result = {}
    rng = np.random.default_rng(0)
    with bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        updates = bus.Inbox(session, keys.policy(run))
        thread = threading.Thread(target=lambda: result.update(r=service.run(cfg, bus.embedded_config(hub), stop)))
        thread.start()
        try:
            assert procs.wait_alive(session, run, "learner", timeout_s=60)
            emb_pub = bus.declare_publisher(session, keys.emb(run, "w0"))
            act_pub = bus.declare_publisher(session, keys.act(run, "expert", "w0"))

            def send(seq: int, episode: int) -> None:
                x = rng.normal(size=(envs, dim)).astype(np.float32)
                emb = _emb_batch(run, "w0", seq, x, np.full(envs, episode), np.full(envs, seq))
                emb_pub.put(emb.encode())
                act_pub.put(ActBatch.answering(emb, "expert", np.tanh(x[:, :2])).encode())

            for seq in range(4):  # 16 training rows of episode 1: a budget of 2 steps
                send(seq, 1)
            got = [decode(updates.get(timeout=60).payload, expect=PolicyUpdate) for _ in range(2)]
            assert [u.version for u in got] == [1, 2]
            for seq in range(4, 8):  # 16 rows of episode 2, a validation episode: no budget
                send(seq, 2)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                infos = [i for i in bus.query_info(session, run) if i.get("service") == "learner"]
                if infos and infos[0]["stats"].get("rows_received") == 32:
                    break
                time.sleep(0.1)
        finally:
            stop.set()
            thread.join(timeout=60)
            updates.close()
    r = result["r"]
    assert r.stats["steps"] == 2 and r.stats["rows_received"] == 32, r.stats
    _, saved = load_checkpoint(tmp_path / "final")
    data = saved["training_data"]
    assert data["rows_received"] == 32 and data["val_rows_in_buffer"] == 16 and data["steps"] == 2, data
    assert saved["policy_version"] == r.published_versions[-1] == 3
