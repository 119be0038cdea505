"""Metrics on synthetic episode streams with known answers."""

from __future__ import annotations

import math
import random

import pytest
from vlnav_testing import episode_record, episode_stream

from vlnav.services.evaluator.metrics import (
    EpisodeRecordError,
    PairingError,
    mcnemar_exact_p,
    paired_comparison,
    summarize,
    wilson_interval,
)


def test_known_stream_summary():
    s = summarize(episode_stream())
    assert s["n"] == 20 and s["successes"] == 15 and s["success_rate"] == 0.75
    lo, hi = s["success_ci95"]
    assert lo == pytest.approx(0.5313, abs=1e-3) and hi == pytest.approx(0.8881, abs=1e-3)
    st = s["steps_success"]
    assert (st["n"], st["mean"], st["min"], st["max"]) == (15, 107.0, 100.0, 114.0)
    assert s["failures"] == {"timeout": 3, "out_of_bounds": 1, "wrong_sphere": 1}
    assert s["path_ratio"]["mean"] == 2.0
    assert s["return"]["mean"] == pytest.approx((sum(range(15)) - 150 - 50) / 20)
    assert s["per_target"]["red"]["n"] == 5 + 5  # episodes 0,3,...,12 plus the five failures (target 0)


def test_order_and_worker_split_do_not_matter():
    recs = episode_stream()
    shuffled = recs[:]
    random.Random(1).shuffle(shuffled)
    for i, r in enumerate(shuffled):
        r["worker"] = f"w{i % 2}"
    assert summarize(recs) == summarize(shuffled)


def test_wilson_edges():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.27 < hi < 0.28
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and 0.72 < lo < 0.73
    lo, hi = wilson_interval(74, 100)
    # by hand: centre 0.7311, half width 0.0848
    assert lo == pytest.approx(0.6463, abs=1e-4) and hi == pytest.approx(0.8160, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_duplicates_and_bad_records_rejected():
    with pytest.raises(EpisodeRecordError, match="duplicate"):
        summarize([episode_record(0), episode_record(0)])
    bad = episode_record(1)
    bad["outcome"] = "crashed"
    with pytest.raises(EpisodeRecordError, match="crashed"):
        summarize([bad])
    with pytest.raises(EpisodeRecordError):
        summarize([])


def test_paired_comparison_counts_and_mcnemar():
    a = [episode_record(i, "success" if i < 8 else "timeout", steps=200) for i in range(10)]
    b = [episode_record(i, "success" if i >= 2 else "timeout", steps=100) for i in range(10)]
    p = paired_comparison(a, b)
    assert (p["both"], p["only_a"], p["only_b"], p["neither"]) == (6, 2, 2, 0)
    assert p["mcnemar_p"] == 1.0
    assert p["steps_both"]["ratio"] == 2.0
    assert mcnemar_exact_p(0, 6) == pytest.approx(2 / 64)
    with pytest.raises(PairingError):
        paired_comparison(a, b[:-1])
    other = [dict(r, target=1) for r in b]
    with pytest.raises(PairingError, match="target"):
        paired_comparison(a, other)


def test_no_success_has_no_step_stats():
    s = summarize([episode_record(i, "timeout") for i in range(4)])
    assert s["success_rate"] == 0.0 and s["steps_success"]["mean"] is None
    assert math.isclose(s["success_ci95"][1], wilson_interval(0, 4)[1])
