"""`vlnav evaluate --record DIR`: a student's evaluation run recorded whole (a real `vlnav evaluate` process
starting encoder, student, recorder and sims), so its actions, paths and images open in Foxglove; read back
with the independent `mcap` reader."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import pytest
from mcap.reader import make_reader
from vlnav_testing import tiny_checkpoint, vlnav

from vlnav.common import messages
from vlnav.common import recording_schema as schema

EPISODES = 2


def _checkpoint(path: Path) -> Path:
    return tiny_checkpoint(path, full_speed=True)


@pytest.mark.slow
def test_a_recorded_student_evaluation_holds_every_step_of_every_episode(tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path / "ckpt")
    rec = tmp_path / "rec"
    out = vlnav(
        "evaluate",
        "--driver",
        "student",
        "--checkpoint",
        str(ckpt),
        "--episodes",
        str(EPISODES),
        "--seed",
        "2000",
        "--num-workers",
        "2",
        "--num-envs",
        "1",
        "--embedded",
        "always",
        "--record",
        str(rec),
        "--json",
        str(tmp_path / "eval.json"),
        "--out",
        str(tmp_path / "run"),
        "--log-level",
        "info",
        timeout=600,
    )
    records = json.loads((tmp_path / "eval.json").read_text())["records"]
    assert len(records) == EPISODES
    assert f"confirmed {EPISODES} episodes on disk" in out.stdout + out.stderr
    print("steps per episode:", [r["steps"] for r in records])
    # The sims waited for the recorder: the first batch of each worker is in the file.
    sim_cfg = json.loads((tmp_path / "run" / "configs" / "default-sim0.json").read_text())
    assert sim_cfg["fields"]["wait_for"] == ["recorder"]

    per_channel: collections.Counter = collections.Counter()
    rows: collections.Counter = collections.Counter()
    first_seq: dict = {}
    batches: dict = {}
    acts = []
    files = sorted(rec.glob("*.mcap"))
    assert files
    for path in files:
        with open(path, "rb") as f:
            for _schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
                per_channel[channel.topic] += 1
                if not channel.topic.startswith("/bus/"):
                    continue
                _key, payload, _t = schema.decode(message.data)
                msg = messages.decode(payload)
                if isinstance(msg, messages.ActBatch):
                    acts.append(msg)
                elif isinstance(msg, (messages.ObsBatch, messages.EmbBatch)):
                    if (msg.KIND, msg.worker, msg.seq) in batches:
                        continue  # re-published
                    batches[(msg.KIND, msg.worker, msg.seq)] = dict(
                        zip(msg.env_ids.tolist(), msg.episodes.tolist(), strict=True)
                    )
                    first_seq[(msg.KIND, msg.worker)] = min(first_seq.get((msg.KIND, msg.worker), msg.seq), msg.seq)
                    for ep in msg.episodes:
                        rows[(msg.KIND, msg.worker, int(ep))] += 1
    seen_acts = set()
    for act in acts:
        if (act.actor, act.worker, act.seq) in seen_acts:
            continue
        seen_acts.add((act.actor, act.worker, act.seq))
        episode_of = batches[("obs", act.worker, act.seq)]
        for env in act.env_ids.tolist():
            rows[(f"act/{act.actor}", act.worker, episode_of[env])] += 1
    for r in records:
        key = (r["worker"], r["episode"])
        assert rows[("obs", *key)] == rows[("emb", *key)] == rows[("act/student", *key)] == r["steps"], (r, rows)
    assert first_seq[("obs", "sim0")] == 0 and first_seq[("obs", "sim1")] == 0
    # What Foxglove shows: the student's wheel commands, the camera, the 3-D scene of each env.
    for r in records:
        env = f"/env/{r['worker']}/{r['env_id']}"
        assert per_channel[f"{env}/action/student"] >= r["steps"]
        assert per_channel[f"{env}/camera"] >= r["steps"]
        assert per_channel[f"{env}/scene"] >= 1 and per_channel[f"{env}/tf"] >= r["steps"]
    assert per_channel["/arena"] >= 1 and per_channel["/episodes"] == 2 * EPISODES
