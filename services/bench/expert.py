"""`vlnav bench expert`: cost of one expert answer (features + policy) per observation batch, PPO against
the analytic pursuit expert as the baseline, on the same real states."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from common import task as task_mod


def measure(batch_rows: int = 8, batches: int = 300, profile: str = "paper") -> dict[str, Any]:
    from services.bench import suite
    from services.expert.policies import make
    from common.env import VecEnv

    task = task_mod.get_profile(profile)
    with VecEnv(task, batch_rows, obs_mode="state") as env:
        for i in range(batch_rows):
            env.reset(i, 0, i)
        states = env.observe().state
    rows, times = [], {}
    for name in ("pursuit", "ppo"):
        expert = make(name, profile)
        expert.act(states)  # warm-up (torch allocations)
        samples = []
        for _ in range(batches):
            t0 = time.perf_counter()
            expert.act(states)
            samples.append(time.perf_counter() - t0)
        stats = suite.percentiles(samples)
        times[name] = stats["p50_us"]
        rows.append({"expert": name, "batch_rows": batch_rows, **stats,
                     "rows_per_s": batch_rows / (np.mean(samples))})
    return {"name": "expert", "rows": rows,
            "ratio": {"value": times["ppo"] / times["pursuit"], "of": "ppo p50 per batch",
                      "against": "pursuit p50 per batch"}}
