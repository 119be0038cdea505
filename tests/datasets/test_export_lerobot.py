"""`vlnav export lerobot` read with pyarrow and PyAV in vlnav's own environment (lerobot's own reading is
test_export_lerobot_readback.py): the v3.0 files and their fields, rewards equal to what the simulator gave,
the episode options, the one-line errors; and the state, reward and done that `vlnav export npz` gained."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from vlnav_testing import record_demos, vlnav

from vlnav.common import dataset, keys
from vlnav.common import task as task_mod
from vlnav.common.env import VecEnv
from vlnav.common.messages import ActBatch, EpisodeEvent, ObsBatch
from vlnav.common.pursuit import PursuitExpert

MAX_STEPS = 120
"""Three pursuit episodes of which one ends in success within it (the others time out)."""


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    return record_demos(tmp_path_factory.mktemp("rec"), run="lr", episodes=3, max_steps=MAX_STEPS, image_px=32)


@pytest.fixture(scope="module")
def exported(rec, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("ds") / "dataset"
    doc = json.loads(vlnav("export", "lerobot", str(rec), "--out", str(out)).stdout)
    return out, doc


def _sim_rewards(episode: int, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rewards and done flags the simulator gives for ``actions`` in ``episode`` (seed 0), step by step."""
    task = task_mod.get_profile("paper", image_size_px=32, max_steps=MAX_STEPS)
    rewards, dones = [], []
    with VecEnv(task, 1, "state") as env:
        env.reset(0, 0, episode)
        for a in actions:
            r = env.step(a[None, :])
            rewards.append(float(r.reward[0]))
            dones.append(bool(r.done[0]))
    return np.array(rewards), np.array(dones)


def test_the_files_hold_what_was_recorded(rec, exported):
    out, doc = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, doc["frames"], doc["tasks"])
    feats = info["features"]
    assert feats["observation.images.ego"]["dtype"] == "video" and feats["observation.images.ego"]["shape"] == [
        32,
        32,
        3,
    ]
    assert feats["observation.images.ego"]["info"]["video.codec"] == "h264"
    assert feats["observation.state"]["names"] == list(task_mod.STATE_FIELDS)
    assert feats["observation.embedding"]["shape"] == [64] and feats["action"]["shape"] == [2]

    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    task_of = dict(zip(tasks.column("task_index").to_pylist(), tasks.column("task").to_pylist(), strict=True))

    demos = dataset.load([rec])
    row = {
        (str(r), int(e), int(s)): i
        for i, (r, e, s) in enumerate(zip(demos.runs, demos.episodes, demos.episode_steps, strict=True))
    }
    recorded = {}
    for obs in dataset.iter_observations([rec]):
        for i, (e, s) in enumerate(zip(obs.episodes, obs.episode_steps, strict=True)):
            recorded[(obs.run, int(e), int(s))] = (obs.state[i], obs.instructions[i])
    assert len(data["index"]) == len(row) and data["index"] == list(range(len(row)))
    assert episodes["vlnav/episode"] == [0, 1, 2] and episodes["vlnav/outcome"] == ["timeout", "success", "timeout"]

    for n, ep in enumerate(episodes["vlnav/episode"]):
        lo, hi = episodes["dataset_from_index"][n], episodes["dataset_to_index"][n]
        assert episodes["length"][n] == hi - lo and data["frame_index"][lo:hi] == list(range(hi - lo))
        idx = [row[("lr", ep, t)] for t in range(hi - lo)]
        actions = np.array(data["action"][lo:hi], dtype=np.float32)
        np.testing.assert_array_equal(actions, demos.actions[idx])
        np.testing.assert_array_equal(np.array(data["observation.embedding"][lo:hi], np.float32), demos.emb[idx])
        states = np.array([recorded[("lr", ep, t)][0] for t in range(hi - lo)])
        np.testing.assert_array_equal(np.array(data["observation.state"][lo:hi], np.float32), states)
        assert [task_of[t] for t in data["task_index"][lo:hi]] == [recorded[("lr", ep, t)][1] for t in range(hi - lo)]
        assert episodes["tasks"][n] == list(dict.fromkeys(task_of[t] for t in data["task_index"][lo:hi]))
        # The rewards the simulator gives for the recorded actions: recomputed from the next step's state
        # (and the last from the return), they match step by step.
        rewards, dones = _sim_rewards(ep, actions)
        np.testing.assert_allclose(np.array(data["next.reward"][lo:hi]), rewards, atol=1e-4)
        assert data["next.done"][lo:hi] == dones.tolist() and dones[-1] and not dones[:-1].any()
        assert data["next.success"][hi - 1] == (episodes["vlnav/outcome"][n] == "success")
        assert episodes["vlnav/return"][n] == pytest.approx(rewards.sum(), abs=1e-4)

    video = out / "videos/observation.images.ego/chunk-000/file-001.mp4"
    import av

    with av.open(str(video)) as f:
        assert sum(1 for _ in f.decode(video=0)) == episodes["length"][1]
    stats = json.loads((out / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.ego"]["mean"]).shape == (3, 1, 1)
    assert stats["action"]["count"] == [len(row)] and len(stats["observation.state"]["q50"]) == task_mod.state_dim
    assert json.loads((out / "meta/vlnav.json").read_text())["encoder"] == "tiny-siglip"


def test_episode_options_choose_what_is_written(rec, tmp_path):
    doc = json.loads(vlnav("export", "lerobot", str(rec), "--out", str(tmp_path / "a"), "--outcome", "success").stdout)
    assert doc["episodes"] == 1 and doc["outcomes"] == {"success": 1}
    doc = json.loads(
        vlnav("export", "lerobot", str(rec), "--out", str(tmp_path / "b"), "--episode", "2", "--episode", "0").stdout
    )
    episodes = pq.read_table(tmp_path / "b/meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["vlnav/episode"] == [0, 2] and episodes["episode_index"] == [0, 1]
    doc = json.loads(vlnav("export", "lerobot", str(rec), "--out", str(tmp_path / "c"), "--max-episodes", "1").stdout)
    assert doc["episodes"] == 1
    proc = vlnav("export", "lerobot", str(rec), "--out", str(tmp_path / "d"), "--driver", "student", check=False)
    assert proc.returncode == 2 and "driven by ['student']" in _error(proc)
    assert not (tmp_path / "d").exists()


def _error(proc) -> str:
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def _state_mode_recording(out_dir: Path) -> Path:
    """A recording of one short state-mode episode (no images, no embeddings): what `vlnav expert evaluate`
    records."""
    from vlnav.services.recorder import RecorderConfig, Recording

    run, worker = "state", "sim0"
    task = task_mod.get_profile("paper", max_steps=5)
    with VecEnv(task, 1, "state") as env, Recording(RecorderConfig(run=run, out_dir=str(out_dir))) as rec:

        def put(key: str, msg) -> None:
            rec.write(key, msg.encode(), time.time_ns())

        env.reset(0, 0, 0)
        put(
            keys.episode(run, worker),
            EpisodeEvent.from_summary(run, worker, "start", env.episode_summary(0), "expert", "paper"),
        )
        expert = PursuitExpert(task)
        for seq in range(5):
            o = env.observe()
            obs = ObsBatch.from_observation(o, run, worker, seq, "expert", "paper", np.zeros(1, np.int64))
            put(keys.obs(run, worker, "none"), obs)
            actions = expert.act(o.state)
            put(keys.act(run, "expert", worker), ActBatch.answering(obs, "expert", actions))
            if env.step(actions).done[0]:
                put(
                    keys.episode(run, worker),
                    EpisodeEvent.from_summary(run, worker, "end", env.episode_summary(0), "expert", "paper"),
                )
                break
    return Path(rec.files[0])


def test_bad_input_is_one_line(rec, exported, tmp_path):
    out = tmp_path / "ds"
    assert "no such file" in _error(
        vlnav("export", "lerobot", str(tmp_path / "nope.mcap"), "--out", str(out), check=False)
    )
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"not really" * 100)
    assert "bad.mcap" in _error(vlnav("export", "lerobot", str(bad), "--out", str(out), check=False))
    existing, _ = exported
    line = _error(vlnav("export", "lerobot", str(rec), "--out", str(existing), check=False))
    assert "--overwrite" in line and (existing / "meta/info.json").exists()
    state = _state_mode_recording(tmp_path / "state")
    assert "no camera images" in _error(vlnav("export", "lerobot", str(state), "--out", str(out), check=False))
    assert not out.exists() and not list(tmp_path.glob(".ds.tmp-*"))


def test_a_second_export_with_overwrite_replaces_the_first(rec, tmp_path):
    out = tmp_path / "ds"
    vlnav("export", "lerobot", str(rec), "--out", str(out), "--max-episodes", "1")
    doc = json.loads(vlnav("export", "lerobot", str(rec), "--out", str(out), "--overwrite").stdout)
    assert doc["episodes"] == 3 and json.loads((out / "meta/info.json").read_text())["total_episodes"] == 3


def test_export_npz_has_state_reward_and_done(rec, tmp_path):
    out = tmp_path / "demos.npz"
    vlnav("export", "npz", str(rec), "--out", str(out))
    demos = dataset.load([rec])
    with np.load(out) as z:
        assert z["state"].shape == (len(demos), task_mod.state_dim) and not np.isnan(z["state"]).any()
        np.testing.assert_array_equal(z["emb"], demos.emb)
        for ep in (0, 1, 2):
            rows = np.flatnonzero(z["episodes"] == ep)
            rewards, dones = _sim_rewards(ep, z["actions"][rows])
            np.testing.assert_allclose(z["reward"][rows], rewards, atol=1e-4)
            np.testing.assert_array_equal(z["done"][rows], dones)
