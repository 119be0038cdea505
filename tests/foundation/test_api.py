"""The in-process Python API (vlnav/api.py, docs/api.md) as a researcher scripts it: ``import vlnav`` is cheap and
registers the gymnasium id; an in-process evaluation gives the episodes `vlnav evaluate` gives, bit for bit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from vlnav_testing import emb_batch, obs_batch, tiny_checkpoint, vlnav

import vlnav as api
from vlnav.common.errors import UserError

RUN_ENV = {**os.environ, "MUJOCO_GL": "egl"}


def _python(code: str, cwd: Path) -> str:
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=cwd, env=RUN_ENV
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_import_vlnav_is_cheap_and_registers_the_gym_id(tmp_path: Path) -> None:
    out = _python(
        "import sys, vlnav; print(sorted(m for m in ('gymnasium', 'torch', 'numpy', 'mujoco') if m in sys.modules))",
        tmp_path,
    )
    assert out.strip() == "[]"  # the console script starts through vlnav/__init__.py too
    # The acceptance line of issue 34, from a directory outside the checkout.
    out = _python("import vlnav, gymnasium as g; o, _ = g.make('vlnav/Nav-v0').reset(seed=0); print(o.shape)", tmp_path)
    assert out.strip() == "(17,)"
    out = _python(  # gymnasium imported first: registered at `import vlnav`
        "import gymnasium as g, vlnav; print('vlnav/Nav-v0' in g.registry)", tmp_path
    )
    assert out.strip() == "True"


def _record(out: Path, emb: np.ndarray) -> Path:
    """Two steps of one env: observation, embedding (tiny-siglip joint) and the expert's action each."""
    import time

    from vlnav.common import keys
    from vlnav.common.messages import ActBatch
    from vlnav.services.recorder import RecorderConfig, Recording

    run = "api"
    with Recording(RecorderConfig(run=run, out_dir=str(out), images="none")) as rec:
        for seq in range(2):
            obs = obs_batch("w0", seq, [0], run=run, state=np.zeros((1, 17), np.float32))
            e = emb_batch("w0", seq, [0], emb, run=run)
            e.model, e.kind = "tiny-siglip", "joint"
            act = ActBatch(run=run, worker="w0", seq=seq, actor="expert", env_ids=e.env_ids, actions=np.ones((1, 2)))
            rec.write(keys.obs(run, "w0", "enc0"), obs.encode(), time.time_ns())
            rec.write(keys.emb(run, "w0"), e.encode(), time.time_ns())
            rec.write(keys.act(run, "expert", "w0"), act.encode(), time.time_ns())
    return out


def test_make_env_embed_act_and_read_back(tmp_path: Path) -> None:
    env = api.make_env(obs_mode="pixels")
    obs, _ = env.reset(seed=3)
    env.close()
    assert obs["image"].shape == (256, 256, 3) and obs["image"].dtype == np.uint8
    encoder = api.load_encoder("tiny-siglip", embedding_kind="joint")
    emb = encoder.encode(obs["image"][None], [obs["instruction"]])
    assert emb.shape == (1, encoder.dim) and np.isclose(np.linalg.norm(emb), 1.0, atol=1e-5)
    policy = api.load_policy(tiny_checkpoint(tmp_path / "ckpt"))
    actions = policy.act(np.repeat(emb, 3, axis=0))
    assert actions.shape == (3, 2) and np.all(np.abs(actions) <= 1.0)
    assert np.array_equal(actions[0], actions[2])  # a row's action does not depend on its neighbours
    rows = api.read_recording(_record(tmp_path / "rec", emb))
    assert len(rows.emb) == len(rows.actions) == 2 and rows.model == "tiny-siglip"
    assert np.array_equal(rows.emb[0], emb[0]) and np.all(rows.actions == 1.0)


def test_bad_input_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not found"):
        api.evaluate(tmp_path / "missing")
    with pytest.raises(UserError, match="no-such-model"):
        api.load_encoder("no-such-model")
    from vlnav.services.learner import CheckpointError

    with pytest.raises(CheckpointError):
        api.load_policy(tmp_path)
    with pytest.raises(AttributeError, match="no attribute 'evaluat'"):
        api.evaluat  # noqa: B018


@pytest.mark.slow
def test_an_in_process_evaluation_repeats_vlnav_evaluate_bit_for_bit(tmp_path: Path) -> None:
    """Same checkpoint and seed: two workers of two envs over the bus, one worker of three envs in process. The
    policy drives full speed ahead (short episodes that end where each start pose sends the robot)."""
    ckpt = tiny_checkpoint(tmp_path / "ckpt", full_speed=True)
    episodes, seed = 4, 7
    args = ("--driver", "student", "--checkpoint", str(ckpt), "--episodes", str(episodes), "--seed", str(seed))
    vlnav(
        "evaluate",
        *args,
        "--num-workers",
        "2",
        "--num-envs",
        "2",
        "--out",
        str(tmp_path / "ev"),
        "--json",
        str(tmp_path / "ev.json"),
        timeout=600,
        env={"MUJOCO_GL": "egl"},
    )
    over_bus = json.loads((tmp_path / "ev.json").read_text())["records"]
    done = []
    result = api.evaluate(ckpt, episodes=episodes, seed=seed, num_envs=3, progress=lambda d, n: done.append((d, n)))
    assert done[-1] == (episodes, episodes)
    assert result.settings["model"] == "tiny-siglip" and result.settings["seed"] == seed
    layout = ("worker", "env_id")  # where an episode ran, not what happened in it
    assert [{k: v for k, v in r.items() if k not in layout} for r in result.records] == [
        {k: v for k, v in r.items() if k not in layout} for r in over_bus
    ]
    assert len({r["steps"] for r in result.records}) > 1  # the episodes differ: a comparison that can fail
    assert result.success_rate == sum(r["outcome"] == "success" for r in over_bus) / episodes
