"""Checkpoints that know what they are: the task facts come from the data (not a default), `vlnav evaluate`
takes a student's encoder, kind, profile and prompt style from its checkpoint, and an option that disagrees is
one line naming both values, before any service starts.

``record_demos`` (tests/vlnav_testing.py) writes the real recordings they train on.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from vlnav_testing import record_demos, vlnav

from vlnav.services.learner import facts
from vlnav.services.learner.checkpoint import load_checkpoint


def _errors(proc) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.startswith("error:")]


def _train(data: Path, out: Path, *args: str, check: bool = True):
    return vlnav(
        "learner", "train", "--data", str(data), "--out", str(out), "--epochs", "3", "--no-progress", *args, check=check
    )


@pytest.fixture(scope="module")
def color_demos(tmp_path_factory) -> Path:
    return record_demos(tmp_path_factory.mktemp("color"), run="color", prompt_style="color-only", episodes=3)


@pytest.fixture(scope="module")
def text_demos(tmp_path_factory) -> Path:
    return record_demos(tmp_path_factory.mktemp("text"), run="text", embedding_kind="text", episodes=4, max_steps=60)


def test_colour_only_demonstrations_give_a_colour_only_checkpoint(color_demos, tmp_path):
    _train(color_demos, tmp_path / "ck")
    _, config = load_checkpoint(tmp_path / "ck")
    assert (config["prompt_style"], config["profile"], config["instruction_update"]) == (
        "color-only",
        "paper",
        "episode",
    )
    sources = config["training_data"]["task_facts"]
    assert sources["prompt_style"] == "data" and sources["profile"] == "data"
    assert "observation batches" in sources["evidence"]


def test_an_option_that_contradicts_the_data_is_one_line_naming_both(color_demos, tmp_path):
    proc = _train(color_demos, tmp_path / "ck", "--prompt-style", "spatial", check=False)
    lines = _errors(proc)
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "spatial" in lines[0] and "color-only" in lines[0]
    assert not (tmp_path / "ck").exists()


def test_the_instruction_rule_is_read_from_the_data(tmp_path):
    # Recordings whose episode events do not state the rule: it is read off the instructions. The pursuit
    # expert turns toward its goal, so a word recomputed every step changes within the episode.
    per_step = record_demos(
        tmp_path / "a", run="a", episodes=2, max_steps=60, instruction_update="step", state_rule=False
    )
    shown = facts.task_facts([per_step])
    assert (shown.profile, shown.prompt_style, shown.instruction_update) == ("paper", "spatial", "step")
    per_episode = record_demos(tmp_path / "b", run="b", episodes=2, max_steps=60, state_rule=False)
    assert facts.task_facts([per_episode]).instruction_update == "episode"
    # Events that state it are taken at their word (every 7 steps: no instruction needs to change for it).
    stated = record_demos(tmp_path / "c", run="c", episodes=2, max_steps=30, instruction_update=7)
    assert facts.task_facts([stated]).instruction_update == 7
    with pytest.raises(facts.UserError, match="differ in their instruction update"):
        facts.task_facts([per_step, per_episode])


@pytest.mark.slow
def test_evaluate_takes_the_text_kind_from_the_checkpoint(text_demos, tmp_path):
    ck = tmp_path / "bc-text"
    _train(text_demos, ck)
    out = tmp_path / "eval"
    proc = vlnav(
        "evaluate",
        "--run",
        f"facts-{time.monotonic_ns()}",
        "--driver",
        "student",
        "--checkpoint",
        str(ck),
        "--episodes",
        "2",
        "--workers",
        "1",
        "--envs",
        "2",
        "--out",
        str(out),
        "--json",
        str(out / "eval.json"),
        "--timeout-s",
        "400",
        timeout=600,
    )
    doc = json.loads((out / "eval.json").read_text())
    assert doc["config"]["embedding_kind"] == "text" and doc["config"]["model"] == "tiny-siglip"
    assert len(doc["records"]) == 2, proc.stdout
    encoder_cfg = next(json.loads(p.read_text()) for p in (out / "configs").glob("*encoder*.json"))
    assert encoder_cfg["fields"]["embedding_kind"] == "text"


def test_evaluate_refuses_a_disagreeing_option_before_starting_anything(text_demos, tmp_path):
    ck = tmp_path / "bc-text"
    _train(text_demos, ck)
    out = tmp_path / "eval"
    t0 = time.monotonic()
    proc = vlnav(
        "evaluate", "--checkpoint", str(ck), "--kind", "joint", "--out", str(out), "--episodes", "2", check=False
    )
    lines = _errors(proc)
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "--kind joint" in lines[0] and "'text'" in lines[0]
    assert not out.exists() and time.monotonic() - t0 < 60


def test_a_checkpoint_whose_encoder_cannot_load_is_refused_before_any_service(text_demos, tmp_path):
    ck = tmp_path / "bc"
    _train(text_demos, ck)
    config = json.loads((ck / "config.json").read_text())
    config["model"] = "tiny-sigclip"
    (ck / "config.json").write_text(json.dumps(config))
    out = tmp_path / "eval"
    proc = vlnav(
        "evaluate", "--checkpoint", str(ck), "--out", str(out), "--episodes", "2", "--embedded", "always", check=False
    )
    assert proc.returncode == 2 and "tiny-sigclip" in proc.stderr, proc.stderr
    assert not (out / "logs").exists() or not list((out / "logs").glob("*.log"))


def test_every_fact_of_the_checkpoint_settles_the_evaluation(text_demos, tmp_path):
    from vlnav.common.errors import UserError
    from vlnav.services.stack.config import EvalConfig

    ck = tmp_path / "bc"
    _train(text_demos, ck)
    config = json.loads((ck / "config.json").read_text())
    config.update(model="tiny-clip", profile="reference", prompt_style="color-only")
    config["instruction_update"] = "step"  # the reference profile's rule
    (ck / "config.json").write_text(json.dumps(config))
    cfg = EvalConfig(checkpoint=ck)
    assert (cfg.model, cfg.embedding_kind, cfg.profile, cfg.prompt_style) == (
        "tiny-clip",
        "text",
        "reference",
        "color-only",
    )
    assert EvalConfig(checkpoint=ck, model="tiny-clip", prompt_style="colour-only").prompt_style == "color-only"
    with pytest.raises(UserError, match="--model tiny-siglip disagrees .* encoder 'tiny-clip'"):
        EvalConfig(checkpoint=ck, model="tiny-siglip")
    with pytest.raises(UserError, match="--profile paper disagrees .* task profile 'reference'"):
        EvalConfig(checkpoint=ck, profile="paper")
    assert EvalConfig(driver="expert", checkpoint=ck).profile == "paper"  # an expert has no checkpoint facts
    config["profile"] = "paper"  # paper decides the words per episode, the checkpoint learnt per step
    (ck / "config.json").write_text(json.dumps(config))
    with pytest.raises(UserError, match="instruction_update 'step'"):
        EvalConfig(checkpoint=ck)
