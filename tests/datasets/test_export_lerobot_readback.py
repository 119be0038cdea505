"""`vlnav export lerobot` checked by lerobot itself: lerobot 0.7.1's LeRobotDataset, in the Python 3.12
environment that scripts/lerobot_env.sh makes, loads the export of a real recording, and what it returns is
compared here with what vlnav recorded: camera frames within the codec's error, actions, states and
embeddings exact, tasks equal, the episodes' outcomes, an episode filter on them and an action chunk through
a DataLoader. ``VLNAV_LEROBOT_RECORDING`` adds the same check of a recording it names (a pipeline run).

Where that environment is absent the test is skipped with the command that makes it (VLNAV_LEROBOT_ENV names
another place); with VLNAV_REQUIRE_LEROBOT=1 (set by .ci/run, which makes the environment) it fails instead,
so CI never passes it by skipping.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from vlnav_testing import record_demos, vlnav

from vlnav.common import dataset
from vlnav.services.datasets.lerobot_export import recordings_of

ROOT = Path(__file__).resolve().parents[2]
ENV = Path(os.environ.get("VLNAV_LEROBOT_ENV", ROOT / ".venv-lerobot"))
MAKE = "./scripts/lerobot_env.sh"
SCRIPT = Path(__file__).with_name("lerobot_readback.py")
RECORDING_ENV = "VLNAV_LEROBOT_RECORDING"
MEAN_ERROR_MAX, FRAME_ERROR_MAX = 3.0, 6.0
"""Mean absolute pixel error (of 255) allowed over all frames and in any one frame between a recorded image
and lerobot's decoded frame. H.264 at crf 18 in yuv420p, as lerobot stores video: measured 1.7 and 4.0 on these
64 px images; the 4:2:0 colour conversion alone costs about 1.4 (crf 0 on 32 px images)."""


def lerobot_python() -> Path:
    python = ENV / "bin" / "python"
    probe = "import importlib.metadata as m, lerobot.datasets.lerobot_dataset; print(m.version('lerobot'))"
    found = None
    if python.exists():
        proc = subprocess.run([str(python), "-c", probe], capture_output=True, text=True, timeout=120)
        found = proc.stdout.strip() if proc.returncode == 0 else None
    if found == "0.7.1":
        return python
    why = f"no lerobot 0.7.1 in {ENV}" + (f" (found {found})" if found else "")
    message = f"{why}: make it with `{MAKE}` (Python 3.12, about 5.5 GB; VLNAV_LEROBOT_ENV names another place)"
    if os.environ.get("VLNAV_REQUIRE_LEROBOT") == "1":
        pytest.fail(message)
    pytest.skip(message)


def read_back(
    rec: Path, tmp_path: Path, *export_args: str
) -> tuple[dict, dict, list[tuple[str, int, int]], np.ndarray]:
    """Export ``rec``, load the export with lerobot and compare with the recording: actions and embeddings
    exact, tasks equal to the recorded instructions, outcomes, frames within the codec's error. Returns what
    lerobot gave (arrays, facts), the (run, episode, step) of each frame and the frames' mean errors."""
    python = lerobot_python()
    out = tmp_path / "dataset"
    vlnav("export", "lerobot", str(rec), "--out", str(out), *export_args)
    back = tmp_path / "back.npz"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(tmp_path / "hf")}
    proc = subprocess.run(
        [str(python), str(SCRIPT), str(out), str(back)], capture_output=True, text=True, timeout=1800, env=env
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    with np.load(back) as f:
        z = {k: f[k] for k in f.files}
    facts = json.loads(str(z["facts"]))
    keys = [
        (str(z["vlnav/run"][e]), int(z["vlnav/episode"][e]), int(t))
        for e, t in zip(z["episode_index"], z["frame_index"], strict=True)
    ]
    wanted = set(keys)
    rec_files = recordings_of((rec,))  # as the export reads them (a pipeline run directory: its demos/)
    demos = dataset.load(rec_files)
    recorded = {
        (str(r), int(e), int(s)): i
        for i, (r, e, s) in enumerate(zip(demos.runs, demos.episodes, demos.episode_steps, strict=True))
    }
    images, instructions, states = {}, {}, {}
    for obs in dataset.iter_observations(rec_files):
        for row, (ep, step) in enumerate(zip(obs.episodes, obs.episode_steps, strict=True)):
            if (obs.run, int(ep), int(step)) in wanted:  # only those exported: a long recording stays in memory
                images[(obs.run, int(ep), int(step))] = obs.images[row]
                instructions[(obs.run, int(ep), int(step))] = obs.instructions[row]
                states[(obs.run, int(ep), int(step))] = obs.state[row]
    outcomes = dataset.episode_outcomes(rec_files)

    assert facts["codebase_version"] == "v3.0" and facts["frames"] == len(keys) == len(images)
    rows = np.array([recorded[k] for k in keys])
    np.testing.assert_array_equal(z["action"], demos.actions[rows])
    np.testing.assert_array_equal(z["observation.embedding"], demos.emb[rows].astype(np.float32))
    np.testing.assert_array_equal(z["observation.state"], np.stack([states[k] for k in keys]).astype(np.float32))
    assert list(z["tasks"]) == [instructions[k] for k in keys]
    assert [outcomes[(str(r), int(e))] for r, e in zip(z["vlnav/run"], z["vlnav/episode"], strict=True)] == list(
        z["vlnav/outcome"]
    )
    assert int(z["next.done"].sum()) == facts["episodes"] == len(z["vlnav/episode"])

    def error(i: int, key: tuple[str, int, int]) -> float:
        return float(np.abs(z["images"][i].astype(float) - images[key]).mean())

    errors = np.array([error(i, k) for i, k in enumerate(keys)])
    assert errors.mean() < MEAN_ERROR_MAX and errors.max() < FRAME_ERROR_MAX, (
        f"mean abs error per frame: mean {errors.mean():.2f}, max {errors.max():.2f}"
    )
    # Not a frame shifted by one: decoded frames are nearer their own recorded images than their successors'.
    shifted = [error(i, keys[i + 1]) for i in range(len(keys) - 1) if keys[i + 1][:2] == keys[i][:2]]
    assert np.mean(shifted) > errors.mean()
    # The first DataLoader batch: four frames of episode 0, each with the action of its next two steps.
    np.testing.assert_array_equal(z["chunk_actions"], np.stack([demos.actions[rows[i : i + 3]] for i in range(4)]))
    assert not z["chunk_pad"].any()
    print(f"frames {len(keys)}, image error (of 255) mean {errors.mean():.2f} max {errors.max():.2f}; {facts}")
    return z, facts, keys, errors


@pytest.mark.slow
def test_lerobot_reads_back_what_vlnav_recorded(tmp_path):
    lerobot_python()  # skip (or fail) before recording anything
    rec = record_demos(tmp_path / "rec", run="lr", episodes=3, max_steps=120, image_px=64)
    z, facts, keys, _ = read_back(rec, tmp_path)
    assert facts["episodes"] == 3 and list(z["vlnav/outcome"]) == ["timeout", "success", "timeout"]
    assert int(z["next.success"].sum()) == 1 and bool(z["next.success"][keys.index(("lr", 1, 113))])
    assert facts["success_episodes"] == [1] and facts["success_frames"] == sum(k[1] == 1 for k in keys)


@pytest.mark.skipif(not os.environ.get(RECORDING_ENV), reason=f"{RECORDING_ENV} names no recording to check")
def test_lerobot_reads_back_a_given_recording(tmp_path):
    """Opt-in: the recordings ``$VLNAV_LEROBOT_RECORDING`` names (e.g. a pipeline run directory), its first
    8 episodes (lerobot decodes about 6 frames of 256 px a second here)."""
    _, facts, _, errors = read_back(Path(os.environ[RECORDING_ENV]), tmp_path, "--max-episodes", "8")
    assert facts["episodes"] >= 1
