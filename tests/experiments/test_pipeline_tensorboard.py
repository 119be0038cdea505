"""`vlnav pipeline --tensorboard` (services/experiments/tracking.py): the run read back with TensorBoard's own reader,
EventAccumulator: evaluation success and outcome counts per policy, BC curves per student, the settings as
hparams with the headline metrics, the report's figures."""

from __future__ import annotations

import json

import pytest
from vlnav_testing import DAGGER_MEMORY, episode_record, report_meta, run_pipeline, small_pipeline

from vlnav.services.evaluator import write_report
from vlnav.services.experiments import tracking

pytest.importorskip("tensorboard", reason="the optional extra `tensorboard` is not installed")
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

EXPERT = "expert (ppo)"
STUDENT = "student (joint, spatial prompt)"
CONTROL = "control (text-only embedding)"


def read(path):
    acc = EventAccumulator(str(path), size_guidance={"images": 0, "scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def scalar(acc, tag):
    (event,) = acc.Scalars(tag)
    return event.value


def synthetic_run(tmp_path):
    """A report as the pipeline writes it: the expert, two BC seeds of the student and of a control, their
    checkpoints' loss curves and the run's settings."""
    expert = [episode_record(i) for i in range(10)]
    outcome = {0: "success", 1: "out_of_bounds", 2: "timeout", 3: "wrong_sphere"}
    results = {EXPERT: expert}
    students = {}
    for setting, successes in ((STUDENT, (6, 8)), (CONTROL, (2, 3))):
        for k, n in enumerate(successes):
            label = f"{setting} · seed {k}"
            results[label] = [episode_record(i, "success" if i < n else outcome[1 + i % 3]) for i in range(10)]
            ckpt = tmp_path / "ckpt" / f"{len(students)}"
            ckpt.mkdir(parents=True)
            (ckpt / "bc_loss.csv").write_text(
                f"epoch,train_loss,val_loss,lr\n1,0.5,0.6,0.001\n2,0.{k + 2},0.3,0.0005\n"
            )
            students[label] = {"setting": setting, "seed": k, "checkpoint": str(ckpt)}
    groups = {s: [f"{s} · seed {k}" for k in (0, 1)] for s in (STUDENT, CONTROL)}
    encoder = {"model": "tiny-siglip", "deterministic": True, "max_batch": 32}  # the encoder section, in part
    config = {"encoder": encoder, "epochs": 2, "bc_seeds": 2, "controls": True, "expert_checkpoint": None}
    extras = {
        "wall_time_s": 75.8,
        "stage_times_s": {"train BC joint seed 0": 5.1, "evaluate expert": 7.1},
        "students": students,
        "pipeline_config": {**config, "out": str(tmp_path), "resume": True},
        "demonstrations": {"expert demonstrations (spatial)": {"episodes": 3, "success_rate": 1.0}},
    }
    write_report(
        tmp_path / "run",
        results,
        report_meta(eval_episodes=10),
        extras=extras,
        groups=groups,
        comparisons=[(STUDENT, CONTROL), (STUDENT, EXPERT)],
        controls=True,
    )
    return tmp_path / "run"


def test_a_run_reads_back_from_tensorboard(tmp_path):
    run = synthetic_run(tmp_path)
    root = tracking.write_run(run)
    assert root == run / "tensorboard"
    acc = read(root)
    # Every policy's success and outcome counts, as the report has them.
    assert scalar(acc, f"eval/{EXPERT}/success_rate") == 1.0
    assert scalar(acc, f"eval/{STUDENT} · seed 1/success_rate") == pytest.approx(0.8)
    control = f"eval/{CONTROL} · seed 0"
    assert (scalar(acc, f"{control}/successes"), scalar(acc, f"{control}/episodes")) == (2, 10)
    doc = json.loads((run / "report.json").read_text())
    failures = doc["policies"][f"{CONTROL} · seed 0"]["summary"]["failures"]
    assert {o: scalar(acc, f"{control}/{o}") for o in failures} == failures and sum(failures.values()) == 8
    assert [e.value for e in acc.Scalars(f"setting/{STUDENT}/success_rate_by_seed")] == pytest.approx([0.6, 0.8])
    assert scalar(acc, f"setting/{STUDENT}/pooled_rate") == pytest.approx(0.7)
    assert scalar(acc, f"test/{STUDENT} vs {CONTROL}/mcnemar_p") == pytest.approx(2 / 2**9)
    assert scalar(acc, "stage_time_s/evaluate expert") == pytest.approx(7.1)
    images = acc.Tags()["images"]
    assert {"figures/success.png", "figures/cumulative_reward.png"} <= set(images)
    assert acc.Images("figures/success.png")[0].width > 100
    # One run per student: the BC curves with the tags of `vlnav learner train --tensorboard`.
    curves = sorted(p.name for p in (root / "bc").iterdir())
    assert curves == sorted(tracking.run_name(label) for label in doc["extras"]["students"])
    seed1 = read(root / "bc" / tracking.run_name(f"{STUDENT} · seed 1"))
    assert [(e.step, round(e.value, 6)) for e in seed1.Scalars("bc/train_loss")] == [(1, 0.5), (2, 0.3)]
    assert {"bc/val_loss", "bc/lr"} <= set(seed1.Tags()["scalars"])
    # The settings as hparams (those that change no result left out), the headline metrics beside them.
    from tensorboard.plugins.hparams import plugin_data_pb2

    hp = read(root / "hparams")
    content = hp.PluginTagToContent("hparams")["_hparams_/session_start_info"]
    start = plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info
    assert start.hparams["encoder.model"].string_value == "tiny-siglip" and start.hparams["epochs"].number_value == 2
    assert start.hparams["expert_checkpoint"].string_value == "none"
    assert "out" not in start.hparams and "resume" not in start.hparams
    assert "encoder.deterministic" in start.hparams and "encoder.max_batch" not in start.hparams
    assert scalar(hp, f"headline/{STUDENT}/mean") == pytest.approx(0.7)
    # Written again (a resumed run): the directory is the report's, not two runs' points.
    tracking.write_run(run)
    assert len(list(root.glob("events.out.tfevents.*"))) == 1
    assert len(read(root).Scalars(f"eval/{EXPERT}/success_rate")) == 1


@pytest.mark.slow
@pytest.mark.timeout(2700)  # the shared run directory's steps, when this test is the first to ask for them
def test_a_pipeline_run_logs_every_policy_to_tensorboard(resumed_run):
    # The shared small run directory (vlnav_testing.resumed_run) as its last step left it (BC, memory, DAgger),
    # resumed with its options and --tensorboard: every stage is reused (not one more pipeline run: seconds),
    # and the results stay as they were, so the tests that read the directory after this one see the same.
    out = resumed_run.out
    before = json.loads((out / "report.json").read_text())
    proc = run_pipeline(*small_pipeline(epochs=3), *DAGGER_MEMORY, "--tensorboard", "--resume", "--out", str(out))
    assert f"tensorboard: {out / 'tensorboard'}" in proc.stdout
    doc = json.loads((out / "report.json").read_text())
    assert doc["extras"]["resumed"] and doc["meta"]["date"] == before["meta"]["date"]
    assert doc["fingerprints"] == before["fingerprints"]
    acc = read(out / "tensorboard")
    assert len(doc["policies"]) >= 6  # the expert, the student, with memory, DAgger (both chains), BC at its budget
    for label, policy in doc["policies"].items():
        summary = policy["summary"]
        assert scalar(acc, f"eval/{label}/success_rate") == summary["success_rate"], label
        assert scalar(acc, f"eval/{label}/out_of_bounds") == summary["failures"]["out_of_bounds"], label
    for label in doc["extras"]["students"]:  # DAgger's intermediate students too: each trained one
        assert read(out / "tensorboard" / "bc" / tracking.run_name(label)).Scalars("bc/train_loss"), label
    assert {"figures/trajectories.png", "figures/dagger_curve.png"} <= set(acc.Tags()["images"])
