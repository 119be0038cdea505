"""The stack description: every child an orchestrator starts is a service config that its own command reads
back from the file the launcher writes; the orchestration commands' user errors are one line, exit 2."""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import replace

import pytest
from vlnav_testing import vlnav

from vlnav.common.config import config_json, load_config, save_config
from vlnav.common.errors import UserError
from vlnav.services.experiments import dagger, reencode
from vlnav.services.experiments.config import CompareConfig, PipelineConfig, ledger_settings
from vlnav.services.expert import ExpertEvalConfig
from vlnav.services.stack import description
from vlnav.services.stack.config import EvalConfig
from vlnav.services.stack.launcher import vlnav_argv


def stacks(tmp_path):
    ckpt = tmp_path / "bc"
    ckpt.mkdir()
    pipe = PipelineConfig(out=tmp_path / "run", expert_policy="pursuit")
    yield from description.evaluation(
        EvalConfig(driver="student", checkpoint=ckpt, embedding_kind="text", prompt_style="colour-only", num_workers=2)
    )
    yield from description.evaluation(EvalConfig(driver="expert", expert_policy="scripted"))
    yield from description.evaluation(EvalConfig(driver="expert", expert_policy="pursuit"))
    yield from description.demonstrations(pipe, "r-demos-color", "color-only", tmp_path / "demos")
    yield from description.dagger_iteration(pipe, "r-dagger1-s0", ckpt, tmp_path / "dagger", 0.5, 100)
    online = dagger.online_learner_settings(pipe, 1, [tmp_path / "demos"], tmp_path / "online")
    yield from description.dagger_iteration(pipe, "r-odagger1-s1", ckpt, tmp_path / "odagger", 0.5, 100, online=online)
    yield list(description.expert_check(ExpertEvalConfig(policy="pursuit", episodes=3, num_envs=8), "check"))
    yield [
        reencode.service("reencode", [str(tmp_path / "a.mcap")], tmp_path / "b.mcap", "tiny-clip", "image"),
        description.train(
            "train", [str(tmp_path / "demos")], tmp_path / "bc2", 3, "tiny-siglip", "paper", "color-only"
        ),
    ]


def test_every_child_starts_from_the_config_file_the_launcher_writes(tmp_path):
    services = [svc for group in stacks(tmp_path) for svc in group]
    for svc in services:
        path, cmd = svc.command
        assert cmd.config is type(svc.config)
        config_file = save_config(svc.config, tmp_path / "configs" / f"{svc.name}.json")
        argv = svc.argv(config_file)
        assert argv[: len(path)] == list(path) and argv[argv.index("--config") + 1] == str(config_file)
        # What the child's own command makes of that command line is the config that was described.
        assert description.config_of_argv(argv) == svc.config, svc.name
    sims = [svc.config for svc in description.evaluation(EvalConfig(checkpoint=tmp_path / "bc", num_workers=3))[1]]
    assert [(s.worker_index, s.num_workers, s.obs_mode, s.evaluation) for s in sims] == [
        (i, 3, "pixels", True) for i in range(3)
    ]


def test_color_only_has_one_spelling(tmp_path):
    assert EvalConfig(prompt_style="colour-only").prompt_style == "color-only"
    (_enc, _student), sims = description.evaluation(EvalConfig(prompt_style="colour-only", checkpoint=tmp_path))
    assert dict(sims[0].config.task_overrides) == {"prompt_style": "color-only"}
    with pytest.raises(ValueError, match="twice"):
        CompareConfig(models=("tiny-clip", "tiny-clip"))
    assert CompareConfig(models=("tiny-clip", "tiny-vilt")).encoder.model == "tiny-clip"


def test_the_pipeline_holds_the_encoders_config_and_still_reads_its_old_keys(tmp_path):
    # Every stage's encoder is the pipeline's encoder section under the stage's run.
    pipe = PipelineConfig(out=tmp_path / "run", encoder=replace(PipelineConfig.ENCODER, model="tiny-clip"))
    (enc, *_), _sims = description.demonstrations(pipe, "r-demos", "spatial", tmp_path / "demos")
    assert enc.name == "r-demos-encoder" and enc.config == replace(pipe.encoder, run="r-demos", ident="enc0")
    (enc, *_), _sims = description.dagger_iteration(pipe, "r-dagger1-s0", tmp_path, tmp_path / "d", 0.5, 100)
    assert enc.config == replace(pipe.encoder, run="r-dagger1-s0", ident="enc0")
    assert PipelineConfig().encoder.model == "sim-siglip" and PipelineConfig().encoder.deterministic is True
    # The section's options and the old spellings on the command line.
    section = description.config_of_argv(["pipeline", "--encoder.model", "tiny-clip", "--no-encoder.deterministic"])
    old = description.config_of_argv(["pipeline", "--model", "tiny-clip", "--no-deterministic"])
    assert section.encoder == old.encoder == replace(PipelineConfig.ENCODER, model="tiny-clip", deterministic=False)
    # A pipeline-config.json written before the section still loads, and the ledger keeps the old names.
    before = tmp_path / "pipeline-config.json"
    fields = {"model": "tiny-vilt", "deterministic": False, "epochs": 2}
    before.write_text(json.dumps({"config": "vlnav.services.experiments.config.PipelineConfig", "fields": fields}))
    loaded = load_config(PipelineConfig, before)
    assert loaded.encoder == replace(PipelineConfig.ENCODER, model="tiny-vilt", deterministic=False)
    assert loaded.epochs == 2
    assert ledger_settings(loaded, "model", "deterministic", "epochs") == {
        "model": "tiny-vilt",
        "deterministic": "False",
        "epochs": "2",
    }
    assert config_json(loaded) == config_json(load_config(PipelineConfig, save_config(loaded, tmp_path / "again.json")))
    # The rest of the section stays the service's: the evaluations and the re-encoded controls use those defaults.
    odd = tmp_path / "odd.json"
    odd.write_text(json.dumps({"encoder": {"max_batch": 16, "device": "cpu"}}))
    with pytest.raises(UserError, match=r"encoder.device, encoder.max_batch: a pipeline sets only encoder.model"):
        load_config(PipelineConfig, odd)


@pytest.mark.parametrize(
    "args",
    [
        ["pipeline", "--model", "tiny-sigclip"],
        ["reencode", "missing.mcap", "--model", "tiny-sigclip", "--out", "new.mcap"],
        ["compare", "--models", "tiny-siglip,tiny-sigclip"],
        ["pipeline", "--model", "no-such-org/no-such-model", "--no-controls"],
        ["evaluate", "--driver", "pilot"],
        ["evaluate", "--driver", "expert", "--model", "no-such-model"],  # once silently ignored, exit 0
        # Once a "stopped at 0/2" progress line and a run folder with its logs/ before the error.
        ["evaluate", "--checkpoint", "missing", "--episodes", "2"],
    ],
)
def test_user_errors_are_one_line_exit_2(args, tmp_path):
    proc = subprocess.run(
        vlnav_argv(*args, *(["--out", str(tmp_path / "o")] if args[0] != "reencode" else [])),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert not (tmp_path / "o").exists()  # refused before anything ran


def test_expert_actions_reach_the_demonstrations_expert_and_bad_values_are_named(tmp_path) -> None:
    from typer.testing import CliRunner

    from vlnav.services.cli import app

    sampled = PipelineConfig(out=tmp_path / "run", expert_actions="sampled")
    services, _ = description.demonstrations(sampled, "r", "spatial", tmp_path / "demos")
    (expert,) = [s for s in services if s.kind == "expert"]
    assert expert.config.sample is True and expert.config.sample_seed == sampled.train_seed
    mean = PipelineConfig(out=tmp_path / "run")
    (expert,) = [s for s in description.demonstrations(mean, "r", "spatial", tmp_path / "d")[0] if s.kind == "expert"]
    assert expert.config.sample is False
    for args, needle in (
        (["--expert-actions", "noisy"], "'noisy'"),
        (["--expert-actions", "sampled", "--expert-policy", "pursuit"], "needs expert_policy=ppo"),
    ):
        res = CliRunner().invoke(app, ["pipeline", *args, "--print-config"])
        assert res.exit_code == 2 and needle in res.output and res.output.count("\n") == 1, res.output


def test_dagger_with_memory_is_a_second_chain_with_names_of_its_own(tmp_path) -> None:
    import threading

    from vlnav.services.experiments.pipeline import Pipeline

    plain = Pipeline(PipelineConfig(out=tmp_path / "a", dagger_iterations=2, controls=False), threading.Event())
    assert [v.label for v in plain.settings()] == [
        "student (joint, spatial prompt)",
        "DAgger, iteration 2 (joint, spatial prompt)",
        "BC at DAgger's episodes (joint, spatial prompt)",
    ]
    cfg = PipelineConfig(out=tmp_path / "b", dagger_iterations=2, context=3, controls=False)
    pipe = Pipeline(cfg, threading.Event())
    memory = "(joint, spatial prompt, last 3 embeddings)"
    assert [v.label for v in pipe.settings()] == [
        "student (joint, spatial prompt)",
        f"student with memory {memory}",
        "DAgger, iteration 2 (joint, spatial prompt)",
        f"DAgger with memory, iteration 2 {memory}",
        "BC at DAgger's episodes (joint, spatial prompt)",
        f"BC with memory at DAgger's episodes {memory}",
    ]
    plain_chain, memory_chain = (pipe.dagger_variants(b) for b in pipe.dagger_bases())
    assert [v.context for v in plain_chain] == [1, 1] and [v.context for v in memory_chain] == [3, 3]
    # Checkpoint folders (and so ledger stages) of every student differ; the plain chain's names predate memory.
    slugs = [v.slug for v in (*pipe.settings(), *plain_chain, *memory_chain)]
    assert len(set(slugs)) == 8 and plain_chain[0].slug == "dagger1-joint-spatial"
    assert [dagger.chain_tag(b) for b in pipe.dagger_bases()] == ["", "ctx3"]


def test_a_dagger_iteration_mixes_the_expert_into_the_students_drive_and_bad_values_are_named(tmp_path) -> None:
    from typer.testing import CliRunner

    from vlnav.services.cli import app

    pipe = PipelineConfig(out=tmp_path / "run", dagger_iterations=2, dagger_beta=0.5)
    services, sims = description.dagger_iteration(pipe, "r", tmp_path / "bc", tmp_path / "d", 0.25, 200)
    assert sorted(s.kind for s in services) == ["encoder", "expert", "recorder", "student"]
    assert {(s.config.driver, s.config.expert_mix, s.config.seed) for s in sims} == {("student", 0.25, 200)}
    assert "expert" in sims[0].config.wait_for and "recorder" in sims[0].config.wait_for
    # Online DAgger: a learner started from the student's checkpoint, the student following it, sims waiting for it.
    online = dagger.online_learner_settings(pipe, 0, [tmp_path / "demos"], tmp_path / "out")
    services, sims = description.dagger_iteration(pipe, "r", tmp_path / "bc", tmp_path / "d", 0.25, 200, online=online)
    by_kind = {s.kind: s.config for s in services}
    assert sorted(by_kind) == ["encoder", "expert", "learner", "recorder", "student"]
    assert by_kind["learner"].init_checkpoint == by_kind["student"].checkpoint == tmp_path / "bc"
    assert by_kind["learner"].prefill == (tmp_path / "demos",) and by_kind["student"].follow == "r"
    assert "learner" in sims[0].config.wait_for
    for args, needle in (
        (["--dagger-beta", "1.5"], "dagger_beta must be a probability in [0, 1], got 1.5"),
        (["--dagger-iterations", "-1"], "dagger_iterations"),
        (["--dagger-episodes", "0"], "dagger_episodes"),
        (["--dagger-iterations", "2", "--eval-seed", "200"], "eval_seed 200 is the seed of a DAgger iteration"),
        (["--dagger-iterations", "1", "--online", "--context", "4"], "DAgger with memory (a chain from the student"),
    ):
        res = CliRunner().invoke(app, ["pipeline", *args, "--print-config"])
        assert res.exit_code == 2 and needle in res.output and res.output.count("\n") == 1, res.output
    (tmp_path / "given.mcap").write_bytes(b"")
    res = CliRunner().invoke(
        app, ["pipeline", "--dagger-iterations", "1", "--demos", str(tmp_path / "given.mcap"), "--print-config"]
    )
    assert res.exit_code == 2 and "leave out demos" in res.output, res.output
    # `vlnav dagger` is the pipeline with DAgger on and the controls off, and needs at least one iteration.
    shown = json.loads(CliRunner().invoke(app, ["dagger", "--print-config"]).output)
    assert (shown["dagger_iterations"], shown["controls"], shown["out"]) == (2, False, "runs/dagger")
    res = CliRunner().invoke(app, ["dagger", "--dagger-iterations", "0", "--print-config"])
    assert res.exit_code == 2 and "must be >= 1 for vlnav dagger, got 0" in res.output


def test_an_embedded_evaluation_does_not_warn_about_its_own_design(tmp_path) -> None:
    """With nothing at the default endpoint, `vlnav evaluate` starts its services itself: that nobody answered
    is its answer, not a warning (it said `no peer or router connected after 5 s` every time)."""
    args = ("evaluate", "--driver", "expert", "--expert-policy", "scripted", "--episodes", "1")
    proc = vlnav(*args, "--out", str(tmp_path / "ev"), check=False, timeout=180, env={"MUJOCO_GL": "egl"})
    assert proc.returncode == 0, proc.stderr
    assert "WARNING" not in proc.stderr and "no peer or router" not in proc.stderr, proc.stderr


def test_a_step_limit_reaches_the_sims_of_every_stage_and_the_ledger_only_when_set(tmp_path) -> None:
    """--max-episode-steps: the demonstrations', DAgger's and the evaluations' sims get it as the task's
    max_steps; at 0 no stage's inputs name it (runs made before the option stay reusable); below 0: one line."""
    from typer.testing import CliRunner

    from vlnav.services.cli import app
    from vlnav.services.experiments.config import step_limit

    def limits(workers) -> set:
        return {dict(w.config.task_overrides).get("max_steps") for w in workers}

    short = PipelineConfig(out=tmp_path / "run", max_episode_steps=40)
    assert limits(description.demonstrations(short, "r", "spatial", tmp_path / "d")[1]) == {40}
    assert limits(description.dagger_iteration(short, "r", tmp_path / "ck", tmp_path / "m", 0.5, 100)[1]) == {40}
    evaluation = EvalConfig(driver="expert", expert_policy="scripted", max_episode_steps=40)
    assert limits(description.evaluation(evaluation)[1]) == {40}
    assert dagger.iteration_inputs(short, "s", 1, _saved_student(tmp_path))["max_episode_steps"] == "40"
    plain = PipelineConfig(out=tmp_path / "run")
    assert limits(description.demonstrations(plain, "r", "spatial", tmp_path / "d")[1]) == {None}
    assert step_limit(plain) == {} and "max_episode_steps" not in dagger.iteration_inputs(
        plain, "s", 1, _saved_student(tmp_path)
    )
    res = CliRunner().invoke(app, ["pipeline", "--max-episode-steps", "-1", "--print-config"])
    assert res.exit_code == 2 and "max_episode_steps" in res.output and res.output.count("\n") == 1, res.output


def _saved_student(tmp_path):
    ckpt = tmp_path / "student"
    ckpt.mkdir(exist_ok=True)
    (ckpt / "model.safetensors").write_bytes(b"weights")
    return ckpt
