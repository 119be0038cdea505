"""`vlnav report RUN_DIR...`: two runs' report.json (written by the real report writer from synthetic episode
records) combined into one table and one plot; runs that differ in a deciding setting, or repeat one another,
refused in one line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from vlnav_testing import vlnav

from vlnav.common.messages import EpisodeEvent
from vlnav.services.evaluator import write_report

EPISODES = 10


def record(episode: int, success: bool) -> dict:
    return EpisodeEvent(
        run="r",
        worker="sim0",
        event="end",
        episode=episode,
        seed=2000,
        env_id=episode % 2,
        target=episode % 5,
        target_name=["red", "green", "blue", "yellow", "pink"][episode % 5],
        start_pose=[-1.0, 0.0, 0.5],
        driver="student",
        profile="paper",
        outcome="success" if success else "out_of_bounds",
        steps=120 if success else 60,
        ret=5.0 if success else -10.0,
        path_length=2.5,
        straight_line=2.3,
        final_distance=0.05 if success else 1.2,
    ).to_record()


def records(successes: int) -> list[dict]:
    """EPISODES episodes of which the first ``successes`` succeed."""
    return [record(i, i < successes) for i in range(EPISODES)]


def meta(**kw) -> dict:
    base = {
        "model": "tiny-siglip",
        "is_tiny": True,
        "profile": "paper",
        "prompt_style": "spatial",
        "seed": 2000,
        "train_episodes": 40,
        "eval_episodes": EPISODES,
        "vlnav_version": "0.1.0",
        "date": "2026-12-16 10:00:00",
        "machine": "test",
        "instruction update": "episode",
        "BC recipe": "MLP 256,256, 30 epochs = 540 gradient steps",
        "demonstrations": "40 episodes, 5400 transitions (seed 0)",
        "BC seeds": "2 (0..1) per setting",
    }
    return {**base, **kw}


def write_run(out: Path, expert: int, student: list[int], **meta_kw) -> Path:
    """A pipeline-like run directory: the expert and a two-seed joint student, through the real writer."""
    labels = [f"student (joint, spatial prompt) · seed {k}" for k in range(len(student))]
    results = {"expert (ppo)": records(expert), **{lab: records(k) for lab, k in zip(labels, student, strict=True)}}
    write_report(
        out, results, meta(**meta_kw), expert_label="expert (ppo)", groups={"student (joint, spatial prompt)": labels}
    )
    return out


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


def test_two_runs_combine_into_one_table_and_plot(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", expert=10, student=[3, 5])
    # Another demonstration seed: its BC recipe took another number of gradient steps, which is no difference.
    b = write_run(
        tmp_path / "b",
        expert=9,
        student=[6],
        demonstrations="40 episodes, 5310 transitions (seed 1)",
        **{"BC recipe": "MLP 256,256, 30 epochs = 531 gradient steps", "BC seeds": "1 (0..0) per setting"},
    )
    out = tmp_path / "combined"
    proc = vlnav("report", str(a), str(b), "--out", str(out))
    doc = json.loads((out / "runs_report.json").read_text())
    student = doc["settings"]["student (joint, spatial prompt)"]
    rates = [0.3, 0.5, 0.6]
    assert student["runs"] == 2 and student["seeds"] == 3
    assert student["rates"] == pytest.approx(rates)
    mean = sum(rates) / 3
    std = math.sqrt(sum((r - mean) ** 2 for r in rates) / 2)
    assert student["mean"] == pytest.approx(mean) and student["std"] == pytest.approx(std)
    assert (student["successes"], student["n"]) == (14, 30)
    assert student["pooled_ci95"] == pytest.approx(wilson(14, 30), abs=1e-6)
    expert = doc["settings"]["expert (ppo)"]
    assert (expert["runs"], expert["seeds"], expert["successes"], expert["n"]) == (2, 2, 19, 20)
    assert doc["mixed"] == []
    assert [r["name"] for r in doc["runs"]] == ["a", "b"] and all(len(r["run_fingerprint"]) == 64 for r in doc["runs"])
    md = (out / "runs_report.md").read_text()
    lo, hi = wilson(14, 30)
    assert f"| student (joint, spatial prompt) | 2 | 3 | {100 * mean:.1f} ± {100 * std:.1f} |" in md
    assert f"{100 * 14 / 30:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | 14/30 |" in md
    assert "(runs_success.png)" in md and (out / "runs_success.png").stat().st_size > 10_000
    assert "student (joint, spatial prompt): 2 runs, 3 seeds" in proc.stdout
    # A second time into the same directory: refused, then replaced with --overwrite.
    again = vlnav("report", str(a), str(b), "--out", str(out), check=False)
    assert again.returncode == 2 and "exists: pass --overwrite" in again.stderr
    vlnav("report", str(a), str(b), "--out", str(out), "--overwrite")


def _as_old_report(run: Path) -> None:
    """Rewrite ``run``'s report.json as vlnav wrote it before it spelt each concept once (meta.encoder_model)."""
    path = run / "report.json"
    doc = json.loads(path.read_text())
    doc["meta"]["encoder_model"] = doc["meta"].pop("model")
    path.write_text(json.dumps(doc))


def test_an_old_report_with_meta_encoder_model_still_aggregates(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", expert=10, student=[3, 5])
    b = write_run(tmp_path / "b", expert=9, student=[6], **{"BC seeds": "1 (0..0) per setting"})
    _as_old_report(b)
    out = tmp_path / "combined"
    vlnav("report", str(a), str(b), "--out", str(out))
    doc = json.loads((out / "runs_report.json").read_text())
    assert doc["mixed"] == [] and doc["deciding_settings"]["model"] == "tiny-siglip"
    assert "encoder_model" not in doc["deciding_settings"]
    assert doc["settings"]["student (joint, spatial prompt)"]["seeds"] == 3
    # Old and new spelling of another encoder: still told apart, under the one spelling.
    c = write_run(tmp_path / "c", expert=10, student=[4, 4], model="tiny-clip")
    _as_old_report(c)
    proc = vlnav("report", str(a), str(c), "--out", str(tmp_path / "d"), check=False)
    assert proc.returncode == 2 and "'model'" in proc.stderr and "'tiny-clip'" in proc.stderr, proc.stderr


def test_runs_that_measure_different_things_are_refused(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", expert=10, student=[3, 5])
    b = write_run(tmp_path / "b", expert=10, student=[4, 4], model="tiny-clip")
    proc = vlnav("report", str(a), str(b), "--out", str(tmp_path / "c"), check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "'model'" in lines[0] and "'tiny-clip'" in lines[0] and "--allow-mixed" in lines[0]
    assert not (tmp_path / "c").exists()
    vlnav("report", str(a), str(b), "--out", str(tmp_path / "c"), "--allow-mixed")
    doc = json.loads((tmp_path / "c" / "runs_report.json").read_text())
    assert doc["mixed"] == [{"setting": "model", "values": ["tiny-siglip", "tiny-clip"]}]
    assert "**Mixed (combined with --allow-mixed)" in (tmp_path / "c" / "runs_report.md").read_text()


def test_the_same_results_twice_are_refused(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", expert=10, student=[3, 5])
    same = write_run(tmp_path / "same", expert=10, student=[3, 5], date="2026-12-17 09:00:00")
    for args in ((str(a), str(a) + "/"), (str(a), str(same))):
        proc = vlnav("report", *args, "--out", str(tmp_path / "c"), "--allow-mixed", check=False)
        assert proc.returncode == 2 and "count each episode twice" in proc.stderr, proc.stderr
    proc = vlnav("report", str(tmp_path / "nothing"), "--out", str(tmp_path / "c"), check=False)
    assert proc.returncode == 2 and "no report.json" in proc.stderr


AVX2 = {
    "cpu_capability": "AVX2",
    "cpu_capability_env": None,
    "onednn_max_cpu_isa": None,
    "torch": "2.13.0+cpu",
    "threads": 1,
}
BASELINE = {**AVX2, "cpu_capability": "DEFAULT", "cpu_capability_env": "default"}


def test_runs_computed_on_other_cpus_say_so(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", expert=10, student=[3, 5], **{"computed on": AVX2})
    assert (
        "Computed on: AVX2, oneDNN ISA unlimited, torch 2.13.0+cpu, 1 thread per process."
        in (a / "report.md").read_text()
    )
    # The same results from another capability: still refused, and the refusal says where each was computed.
    same = write_run(tmp_path / "same", expert=10, student=[3, 5], **{"computed on": BASELINE})
    proc = vlnav("report", str(a), str(same), "--out", str(tmp_path / "c"), check=False)
    assert proc.returncode == 2 and "although computed on AVX2" in proc.stderr and "DEFAULT (ATEN" in proc.stderr
    # Other results from another capability combine, with the note in the table and on the terminal.
    other = write_run(tmp_path / "other", expert=10, student=[4, 6], **{"computed on": BASELINE})
    proc = vlnav("report", str(a), str(other), "--out", str(tmp_path / "c"))
    assert "their fingerprints are not comparable bit for bit" in proc.stderr
    doc = json.loads((tmp_path / "c" / "runs_report.json").read_text())
    assert doc["computed_on_differs"] and doc["runs"][1]["computed_on"].startswith("DEFAULT")
    assert "cannot be compared bit for bit" in (tmp_path / "c" / "runs_report.md").read_text()
    # Runs computed alike carry no such note.
    twin = write_run(tmp_path / "twin", expert=10, student=[4, 6], **{"computed on": AVX2})
    proc = vlnav("report", str(a), str(twin), "--out", str(tmp_path / "d"))
    assert "not comparable" not in proc.stderr
    assert not json.loads((tmp_path / "d" / "runs_report.json").read_text())["computed_on_differs"]
