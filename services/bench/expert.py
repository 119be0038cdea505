"""`vlnav bench expert`: cost of one expert answer (features + policy) per observation batch, PPO against
the analytic pursuit expert as the baseline, on the same real states."""

from __future__ import annotations

from functools import partial
from typing import Any

from vlnav.common import task as task_mod
from vlnav.services.bench import suite
from vlnav.services.bench.config import ExpertBench

PROFILE = "paper"
"""The task whose states are answered (the repository ships its PPO checkpoint)."""


def run(cfg: ExpertBench) -> dict[str, Any]:
    from vlnav.services.expert import make_expert

    states = suite.observe(task_mod.get_profile(PROFILE), cfg.rows, "state", each=lambda _k, o: o.state.copy())[0]
    rows, times = [], {}
    for name in ("pursuit", "ppo"):
        expert = make_expert(name, PROFILE)
        # The untimed first call takes torch's allocations.
        samples = suite.durations(partial(expert.act, states), cfg.batches)
        stats = suite.percentiles(samples)
        times[name] = stats["p50_us"]
        rows.append(
            {"expert": name, "batch_rows": cfg.rows, **stats, "rows_per_s": cfg.rows / (stats["mean_us"] / 1e6)}
        )
    return {
        "name": "expert",
        "rows": rows,
        "ratio": {
            "value": times["ppo"] / times["pursuit"],
            "of": "ppo p50 per batch",
            "against": "pursuit p50 per batch",
        },
    }
