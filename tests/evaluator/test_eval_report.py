"""Report writers: Markdown + JSON + PNGs from synthetic results, the paper's table beside ours."""

from __future__ import annotations

import json

import pytest
from test_eval_metrics import rec, stream  # same folder (pytest puts it on sys.path)

from services.evaluator import report
from services.evaluator.metrics import summarize


def meta(**kw):
    base = dict(
        encoder_model="tiny-siglip",
        is_tiny=True,
        profile="paper",
        prompt_style="spatial",
        seed=3,
        train_episodes=10,
        eval_episodes=20,
        vlnav_version="0.1.0",
        date="2025-01-01",
        machine="test",
    )
    return {**base, **kw}


def test_evaluation_report(tmp_path):
    student = stream()
    expert = [rec(r["episode"], steps=90, target=r["target"]) for r in student]
    csv = tmp_path / "hist.csv"
    csv.write_text("epoch,train_loss,val_loss,lr\n1,0.5,0.6,0.001\n2,0.2,,0.0009\n")
    paths = report.write_report(
        tmp_path / "rep",
        {"expert (pursuit)": expert, "student (joint, spatial)": student},
        meta(),
        bc_history_csv=csv,
        extras={"wall_s": 12.5},
    )
    for key in ("report_md", "report_json", "success_png", "cumulative_reward_png", "steps_hist_png", "bc_loss_png"):
        assert paths[key].is_file() and paths[key].stat().st_size > 0
    md = paths["report_md"].read_text()
    assert "tiny RANDOM-WEIGHT" in md and "tiny-siglip" in md
    assert "75.0 [53.1, 88.8]" in md  # student 15/20 with Wilson interval
    assert "100.0" in md and "74.0" in md  # the paper's expert and SigLIP rows
    doc = json.loads(paths["report_json"].read_text())
    assert doc["policies"]["student (joint, spatial)"]["paper_row"] == "bc_siglip"
    assert doc["paired"]["student (joint, spatial)"]["only_b"] == 5


def test_controls_do_not_match_paper_rows(tmp_path):
    recs = [rec(i) for i in range(5)]
    paths = report.write_report(tmp_path, {"expert": recs, "student (text-only)": recs}, meta(eval_episodes=5))
    doc = json.loads(paths["report_json"].read_text())
    assert doc["policies"]["student (text-only)"]["paper_row"] is None


def test_bad_meta_rejected(tmp_path):
    with pytest.raises(report.ReportInputError, match="is_tiny"):
        report.write_report(tmp_path, {"expert": [rec(0)]}, meta(is_tiny="yes"))


def test_comparison_and_probe(tmp_path):
    rows = [{"model": m, "is_tiny": True, "summary": summarize(stream())} for m in ("tiny-siglip", "tiny-clip")]
    paths = report.write_comparison(tmp_path, rows)
    assert paths["model_comparison_png"].is_file()
    assert "62.0" in paths["comparison_md"].read_text()  # the paper's CLIP row
    res = {
        "model": "tiny-siglip",
        "is_tiny": True,
        "same_mean": 0.02,
        "same_std": 0.01,
        "diff_mean": 0.03,
        "diff_std": 0.01,
        "n_images": 90,
    }
    p = report.write_spatial_probe(tmp_path, res)
    assert "50.0 %" in p["spatial_probe_md"].read_text() and "26.5 %" in p["spatial_probe_md"].read_text()
