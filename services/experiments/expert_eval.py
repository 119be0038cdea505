"""Expert evaluation: seeded episodes driven by one expert, in this process (VecEnv) or over the bus.

In-process, episode ``k`` of run ``seed`` goes to the next free env, so results do not depend on the
number of envs (the start pose and target come from ``episode_spec(task, seed, k)`` alone).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from vlnav.services.expert import Expert, ExpertEvalConfig, make_expert

log = logging.getLogger(__name__)


def run_in_process(cfg: ExpertEvalConfig, expert: Expert | None = None) -> list[dict[str, Any]]:
    """Episode summaries (``VecEnv.episode_summary``) of ``cfg.episodes`` episodes, in episode order."""
    from vlnav.common.env import VecEnv

    expert = expert or make_expert(cfg.policy, cfg.profile, cfg.checkpoint, cfg.sample, sample_seed=cfg.seed)
    n = min(cfg.num_envs, cfg.episodes)
    results: list[dict[str, Any]] = []
    with VecEnv(cfg.task(), n, obs_mode="state") as env:
        next_episode = 0
        for i in range(n):
            env.reset(i, cfg.seed, next_episode)
            next_episode += 1
        active = np.ones(n, dtype=bool)
        while active.any():
            ids = np.flatnonzero(active)
            step = env.step(expert.act(env.observe(ids).state), ids)
            for row, env_id in enumerate(step.env_ids):
                if step.outcome[row] is None:
                    continue
                results.append(env.episode_summary(int(env_id)))
                if next_episode < cfg.episodes:
                    env.reset(int(env_id), cfg.seed, next_episode)
                    next_episode += 1
                else:
                    active[env_id] = False
    return sorted(results, key=lambda r: r["episode"])


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, outcome counts and mean/min/max steps (of successful episodes, as the paper reports)."""
    outcomes: dict[str, int] = {}
    for r in results:
        outcomes[str(r["outcome"])] = outcomes.get(str(r["outcome"]), 0) + 1
    steps = [int(r["steps"]) for r in results if r["outcome"] == "success"]
    return {
        "episodes": len(results),
        "successes": len(steps),
        "success_rate": len(steps) / len(results) if results else 0.0,
        "outcomes": outcomes,
        "mean_steps": float(np.mean(steps)) if steps else None,
        "min_steps": min(steps) if steps else None,
        "max_steps": max(steps) if steps else None,
        "mean_return": float(np.mean([r["return"] for r in results])) if results else None,
    }


def run_over_bus(
    cfg: ExpertEvalConfig,
    log_dir: Path,
    run: str = "expert-eval",
    timeout_s: float = 600.0,
    stop: threading.Event | None = None,
) -> list[dict[str, Any]]:
    """The same episodes through real processes on an embedded zenoh mesh: `vlnav expert serve` drives one
    `vlnav sim --obs-mode state` worker; the records are the worker's EpisodeEvent 'end' messages.

    Raises LaunchError (from the launcher) when a child dies or does not come up, TimeoutError when the
    episodes do not all end within ``timeout_s``.
    """
    from vlnav.common import bus, keys
    from vlnav.common.messages import EpisodeEvent, MessageError, decode
    from vlnav.services.stack import description
    from vlnav.services.stack.launcher import Launcher, hub_session

    actor, sim = description.expert_check(cfg, run)
    records: dict[int, dict[str, Any]] = {}
    with hub_session() as (session, hub), Launcher(log_dir, hub) as launcher:
        with bus.Inbox(session, keys.episode_all(run)) as inbox:
            launcher.start_service(actor)
            launcher.wait_alive(session, run, "expert", 1, timeout_s=120.0, stop=stop)
            launcher.start_service(sim)
            deadline = time.monotonic() + timeout_s
            while len(records) < cfg.episodes:
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        f"only {len(records)} of {cfg.episodes} episodes ended within {timeout_s:.0f} s;"
                        f" logs in {log_dir}"
                    )
                if stop is not None and stop.is_set():
                    break
                launcher.check()
                item = inbox.get(timeout=0.5)
                if item is None:
                    continue
                try:
                    event = decode(item.payload, expect=EpisodeEvent)
                except MessageError as exc:
                    log.warning("undecodable episode event on %s: %s", item.key, exc)
                    continue
                assert isinstance(event, EpisodeEvent)
                if event.event == "end":
                    records[event.episode] = event.to_record()
            launcher.wait_exit([sim.name], timeout_s=30.0, stop=stop)
    return [records[k] for k in sorted(records)]


PAPER_EXPERT = {"success_rate": 1.0, "mean_steps": 113.97, "min_steps": 73, "max_steps": 154}
"""The authors' PPO expert on their evaluation (215 episodes; notes/reference-code.md)."""


def render(summary: dict[str, Any]) -> str:
    """A two-row table: this expert beside the paper's expert."""

    def fmt(v: Any, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    head = f"{'expert':<34} {'episodes':>8} {'success':>8} {'mean':>8} {'min':>5} {'max':>5}"
    label = f"{summary['policy']}{' (sampled)' if summary['sample'] else ''} {summary['profile']} {summary['via']}"
    ours = (
        f"{label:<34} {summary['episodes']:>8} {fmt(summary['success_rate'], '.1%'):>8} "
        f"{fmt(summary['mean_steps'], '.2f'):>8} {fmt(summary['min_steps'], 'd'):>5} "
        f"{fmt(summary['max_steps'], 'd'):>5}"
    )
    p = PAPER_EXPERT
    paper = (
        f"{'paper expert (authors, reference)':<34} {215:>8} {p['success_rate']:>8.1%} {p['mean_steps']:>8.2f} "
        f"{p['min_steps']:>5} {p['max_steps']:>5}"
    )
    outcomes = ", ".join(f"{k} {v}" for k, v in sorted(summary["outcomes"].items()))
    return "\n".join([head, ours, paper, f"outcomes: {outcomes}; steps of successful episodes"])
