"""DAgger and a student with memory as a user runs them: `vlnav pipeline --dagger-iterations N --context K`,
every service a real process. The
iteration's recording holds, for every step, the student's and the expert's actions and the embeddings; the
sims applied the expert's action on about beta of the rows; the student of iteration i learnt from every label
so far; the report holds the DAgger setting, its paired comparison with BC and the learning curve; the
student with memory was trained on stacked embeddings and evaluated like the others, and DAgger with memory is a
chain of its own from it: recorded apart, retrained with memory on its own labels, compared at its budget. The
DAgger options are added by --resume to the run directory the resume tests share, so its BC stages are reused."""

from __future__ import annotations

import ast
import collections
import json
import re

import pytest
from mcap.reader import make_reader

from vlnav.common import messages
from vlnav.common import recording_schema as schema

BC = "student (joint, spatial prompt)"
DAGGER = "DAgger, iteration 1 (joint, spatial prompt)"
MEMORY = "student with memory (joint, spatial prompt, last 2 embeddings)"
BUDGET = "BC at DAgger's episodes (joint, spatial prompt)"
MEMORY_DAGGER = "DAgger with memory, iteration 1 (joint, spatial prompt, last 2 embeddings)"
MEMORY_BUDGET = "BC with memory at DAgger's episodes (joint, spatial prompt, last 2 embeddings)"


def read_iteration(folder) -> tuple[dict, collections.Counter]:
    """A DAgger iteration's recording: each episode's steps at its end, and rows per (stream, worker, episode)."""
    rows: collections.Counter = collections.Counter()
    ends = {}
    batches: dict = {}
    acts: dict = {}
    for path in sorted(folder.glob("*.mcap")):
        with open(path, "rb") as f:
            for _s, channel, message in make_reader(f, validate_crcs=True).iter_messages():
                if not channel.topic.startswith("/bus/"):
                    continue
                msg = messages.decode(schema.decode(message.data)[1])
                if isinstance(msg, messages.EpisodeEvent) and msg.event == "end":
                    ends[(msg.worker, msg.episode)] = msg.steps
                elif isinstance(msg, (messages.ObsBatch, messages.EmbBatch)):
                    batches.setdefault(
                        (msg.KIND, msg.worker, msg.seq),
                        dict(zip(msg.env_ids.tolist(), msg.episodes.tolist(), strict=True)),
                    )
                elif isinstance(msg, messages.ActBatch):
                    acts.setdefault((msg.actor, msg.worker, msg.seq), msg.env_ids.tolist())
    for (kind, worker, _seq), episodes in batches.items():
        for ep in episodes.values():
            rows[(kind, worker, ep)] += 1
    # An answer can be written before the batch it answers (another route through the mesh): matched at the end.
    for (actor, worker, seq), env_ids in acts.items():
        for env in env_ids:
            rows[(f"act/{actor}", worker, batches[("obs", worker, seq)][env])] += 1
    return ends, rows


@pytest.mark.slow
@pytest.mark.timeout(2700)  # the shared run directory's steps when this test is the first to ask
def test_dagger_pipeline_end_to_end(resumed_run):
    # DAgger with memory added by --resume to the shared small run (vlnav_testing.resumed_run): every DAgger
    # stage ran in that command, and the BC stages it starts from were reused, not redone.
    out = resumed_run.out
    assert {"demos-spatial", "train-joint-spatial-seed0", "eval-expert", "eval-joint-spatial-seed0"} <= set(
        resumed_run.dagger["stages_reused"]
    )
    doc = json.loads((out / "report.json").read_text())
    assert set(doc["settings"]) == {"expert (ppo)", BC, DAGGER, MEMORY, BUDGET, MEMORY_DAGGER, MEMORY_BUDGET}
    pairs = ((DAGGER, BC), (MEMORY, BC), (DAGGER, BUDGET), (MEMORY_DAGGER, MEMORY_BUDGET), (MEMORY_DAGGER, DAGGER))
    for a, b in pairs:
        assert f"{a} vs {b}" in doc["comparisons"]
    # BC at DAgger's episodes: the demonstrations' 3 episodes and the iteration's 2, as expert demonstrations.
    assert doc["extras"]["demonstrations"]["expert demonstrations (spatial, 5 episodes)"]["episodes"] == 5
    memory = json.loads((out / "bc-ctx2-joint-spatial" / "seed0" / "config.json").read_text())
    assert memory["context"] == 2 and len(doc["records"][f"{MEMORY} · seed 0"]) == 2
    curve = doc["extras"]["dagger"]
    assert [p["iteration"] for p in curve] == [0, 1] and [p["beta"] for p in curve] == [1.0, 0.5]
    demo_steps = doc["extras"]["demonstrations"]["expert demonstrations (spatial)"]["steps_total"]
    assert curve[0]["labels"] == demo_steps < curve[1]["labels"]
    assert (out / "dagger_curve.png").stat().st_size > 10_000 and "dagger_curve.png" in (out / "report.md").read_text()

    # The iteration's recording: every step of its episodes on obs, emb, act/student and act/expert.
    ends, rows = read_iteration(out / "dagger" / "seed0" / "iter1")
    assert len(ends) == 2
    for (worker, episode), steps in ends.items():
        for stream in ("obs", "emb", "act/student", "act/expert"):
            assert rows[(stream, worker, episode)] == steps, (stream, worker, episode, rows)

    # The sims mixed the expert in at beta 0.5.
    applied = expert = 0
    for log in (out / "logs").glob("run-dagger1-s0-sim*.log"):
        stats = ast.literal_eval(re.findall(r"sim worker \S+ done: (\{.*\})", log.read_text())[-1])
        applied += stats["env_steps"]
        expert += stats["expert_rows"]
    assert applied == sum(ends.values()) and 0.3 < expert / applied < 0.7, (expert, applied)

    # The DAgger student learnt from the demonstrations and the iteration: every label so far.
    facts = json.loads((out / "bc-dagger1-joint-spatial" / "seed0" / "config.json").read_text())["training_data"]
    assert facts["n_train"] + facts["n_val"] == curve[1]["labels"] == demo_steps + sum(ends.values())
    assert len(facts["files"]) == 2

    # DAgger with memory: its own chain, from the student with memory, recorded apart, retrained with memory
    # on the demonstrations and its own iteration (the student with memory drove it).
    memory_curve = doc["extras"]["dagger_memory"]
    assert [p["iteration"] for p in memory_curve] == [0, 1] and memory_curve[0]["labels"] == demo_steps
    trained = json.loads((out / "bc-dagger1-ctx2-joint-spatial" / "seed0" / "config.json").read_text())
    assert trained["context"] == 2 and len(trained["training_data"]["files"]) == 2
    memory_ends, memory_rows = read_iteration(out / "dagger-ctx2" / "seed0" / "iter1")
    memory_steps = sum(memory_ends.values())
    assert len(memory_ends) == 2 and all(
        memory_rows[(stream, worker, ep)] == steps
        for (worker, ep), steps in memory_ends.items()
        for stream in ("obs", "emb", "act/student", "act/expert")
    )
    assert memory_curve[1]["labels"] == demo_steps + memory_steps
    n = trained["training_data"]["n_train"] + trained["training_data"]["n_val"]
    assert n == demo_steps + memory_steps
    assert list((out / "logs").glob("run-dagger1-ctx2-s0-sim*.log"))
    assert len(doc["records"][f"{MEMORY_DAGGER} · seed 0"]) == 2
