"""Report writers: Markdown + JSON + PNGs from synthetic results, the paper's table beside ours."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from vlnav_testing import episode_record, episode_stream, report_meta

from vlnav.services.evaluator import report
from vlnav.services.evaluator.metrics import summarize


def test_evaluation_report(tmp_path):
    student = episode_stream()
    expert = [episode_record(r["episode"], steps=90, target=r["target"]) for r in student]
    csv = tmp_path / "hist.csv"
    csv.write_text("epoch,train_loss,val_loss,lr\n1,0.5,0.6,0.001\n2,0.2,,0.0009\n")
    paths = report.write_report(
        tmp_path / "rep",
        {"expert (pursuit)": expert, "student (joint, spatial)": student},
        report_meta(),
        bc_history_csv=csv,
        extras={"wall_s": 12.5, "stage_times_s": {"train": 3.0}},
    )
    for key in ("report_md", "report_json", "success_png", "cumulative_reward_png", "steps_hist_png", "bc_loss_png"):
        assert paths[key].is_file() and paths[key].stat().st_size > 0
    md = paths["report_md"].read_text()
    assert "tiny RANDOM-WEIGHT" in md and "tiny-siglip" in md
    assert "75.0 [53.1, 88.8]" in md  # student 15/20 with Wilson interval
    # tiny-siglip is not the paper's model: the paper's table stands apart, no "beside" table.
    assert "The paper's figures (not comparable with ours)" in md and "Ours beside the paper" not in md
    assert "| train | 3 |" in md and "```json" not in md  # a flat extra is a table, not a JSON dump
    doc = json.loads(paths["report_json"].read_text())
    assert doc["settings"]["student (joint, spatial)"]["paper_row"] == "bc_siglip"
    assert doc["comparisons"]["student (joint, spatial) vs expert (pursuit)"]["only_b"] == 5
    printed = doc["fingerprints"]["episode outcomes"]["student (joint, spatial)"]
    assert len(printed) == 64 and printed[:12] in md


def test_paper_numbers_stand_beside_ours_only_for_the_papers_model(tmp_path):
    recs = [episode_record(i) for i in range(5)]
    results = {"expert": recs, "student (joint)": recs}
    m = report_meta(model="google/siglip-so400m-patch14-384", is_tiny=False, eval_episodes=5)
    md = report.write_report(tmp_path / "a", results, m)["report_md"].read_text()
    assert "Ours beside the paper" in md and "74.0" in md
    m = report_meta(model="sim-siglip", is_tiny=False, eval_episodes=5)
    md = report.write_report(tmp_path / "b", results, m)["report_md"].read_text()
    assert "Ours beside the paper" not in md and "is not one of the paper's models" in md


def test_seeds_are_grouped_and_compared_pooled(tmp_path):
    expert = [episode_record(i) for i in range(10)]
    # Two seeds of a student (6/10 and 8/10) and of a control (2/10 and 3/10), on the same episodes.
    student = [[episode_record(i, "success" if i < k else "timeout") for i in range(10)] for k in (6, 8)]
    control = [[episode_record(i, "success" if i < k else "timeout") for i in range(10)] for k in (2, 3)]
    results = {"expert": expert}
    results |= {f"student · seed {j}": r for j, r in enumerate(student)}
    results |= {f"control · seed {j}": r for j, r in enumerate(control)}
    paths = report.write_report(
        tmp_path,
        results,
        report_meta(eval_episodes=10),
        groups={
            "student": ["student · seed 0", "student · seed 1"],
            "control": ["control · seed 0", "control · seed 1"],
        },
        comparisons=[("student", "control"), ("student", "expert")],
    )
    doc = json.loads(paths["report_json"].read_text())
    seeds = doc["settings"]["student"]["seeds"]
    assert seeds["rates"] == [0.6, 0.8] and seeds["successes"] == 14 and seeds["n"] == 20
    assert seeds["mean"] == pytest.approx(0.7) and seeds["std"] == pytest.approx(0.1414, abs=1e-4)
    cmp = doc["comparisons"]["student vs control"]
    # Seed k against seed k: (6 vs 2) gives 4 discordant, (8 vs 3) gives 5, all for the student.
    assert (cmp["n"], cmp["only_a"], cmp["only_b"], cmp["runs"]) == (20, 9, 0, 2)
    assert cmp["mcnemar_p"] == pytest.approx(2 / 2**9)
    vs_expert = doc["comparisons"]["student vs expert"]
    assert (vs_expert["n"], vs_expert["only_b"]) == (20, 6)  # the expert's one run is set against each seed
    md = paths["report_md"].read_text()
    assert "6/10 / 8/10" in md and "70.0 ± 14.1 (60–80)" in md


def test_bad_groups_and_comparisons_rejected(tmp_path):
    recs = [episode_record(i) for i in range(3)]
    with pytest.raises(report.ReportInputError, match="no results"):
        report.write_report(tmp_path, {"a": recs}, report_meta(eval_episodes=3), groups={"g": ["a", "b"]})
    with pytest.raises(report.ReportInputError, match="not a setting"):
        report.write_report(tmp_path, {"a": recs}, report_meta(eval_episodes=3), comparisons=[("a", "zz")])


def test_pictures_made_elsewhere_are_shown_with_the_plots(tmp_path):
    recs = [episode_record(i) for i in range(3)]
    (tmp_path / "videos").mkdir()
    png, mp4 = tmp_path / "trajectories.png", tmp_path / "videos" / "expert-episode0.mp4"
    png.write_bytes(b"png"), mp4.write_bytes(b"mp4")
    figures = {"trajectories_png": (png, "Where each policy went"), "video": (mp4, "Episode video")}
    md = report.write_report(tmp_path, {"expert": recs}, report_meta(eval_episodes=3), figures=figures)["report_md"]
    text = md.read_text()
    assert (
        "![Where each policy went](trajectories.png)" in text and "[Episode video](videos/expert-episode0.mp4)" in text
    )


def test_controls_do_not_match_paper_rows(tmp_path):
    recs = [episode_record(i) for i in range(5)]
    paths = report.write_report(tmp_path, {"expert": recs, "student (text-only)": recs}, report_meta(eval_episodes=5))
    doc = json.loads(paths["report_json"].read_text())
    assert doc["settings"]["student (text-only)"]["paper_row"] is None


def test_only_a_run_with_controls_says_how_to_read_them(tmp_path):
    recs = [episode_record(i) for i in range(5)]
    results = {"expert": recs, "student (joint)": recs}
    plain = report.write_report(tmp_path / "a", results, report_meta(eval_episodes=5))["report_md"].read_text()
    assert "How to read the controls" not in plain and "text-only" not in plain
    results["control (text-only embedding)"] = recs
    md = report.write_report(tmp_path / "b", results, report_meta(eval_episodes=5), controls=True)[
        "report_md"
    ].read_text()
    assert "## How to read the controls" in md and "The **text-only** student" in md


def test_bad_meta_rejected(tmp_path):
    with pytest.raises(report.ReportInputError, match="is_tiny"):
        report.write_report(tmp_path, {"expert": [episode_record(0)]}, report_meta(is_tiny="yes"))


def test_comparison_and_probe(tmp_path):
    rows = [{"model": m, "is_tiny": True, "summary": summarize(episode_stream())} for m in ("tiny-siglip", "tiny-clip")]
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


def test_a_random_so400m_is_named_with_its_depth_input_and_one_row_calls() -> None:
    from vlnav.services.experiments import pipeline_report
    from vlnav.services.experiments.config import PipelineConfig

    assert pipeline_report.encoder_description("so400m-random").endswith("random weights (for speed only)")
    assert "its first 1 of 27 layers" in pipeline_report.encoder_description("so400m-random-L1")
    assert pipeline_report._encoder_input("so400m-random-L1") == "384 px (resized from the 256 px camera)"
    meta = pipeline_report.pipeline_meta(PipelineConfig(encoder=replace(PipelineConfig.ENCODER, model="so400m-random")))
    assert meta["encoder batching"] == "deterministic: every model call of exactly 1 row"
    assert pipeline_report.pipeline_meta(PipelineConfig())["encoder batching"].endswith("of exactly 32 rows (padded)")


@pytest.mark.parametrize(("profile", "says"), [("reference", "so they are its anchor"), ("paper", "no anchor")])
def test_the_report_says_which_profile_the_papers_figures_anchor(tmp_path, profile: str, says: str) -> None:
    """The paper's 74 % came from the authors' code (instruction recomputed every frame, 0.3 m): our
    `reference` profile. A `paper` run is not set against it as if it were."""
    recs = [episode_record(i) for i in range(5)]
    m = report_meta(model="google/siglip-so400m-patch14-384", is_tiny=False, eval_episodes=5, profile=profile)
    paths = report.write_report(tmp_path / profile, {"expert": recs, "student (joint)": recs}, m)
    assert says in paths["report_md"].read_text()
    assert says in json.loads(paths["report_json"].read_text())["paper_anchor"]
