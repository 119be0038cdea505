"""Expert actor service: subscribes keys.obs_all(run); answers every ObsBatch that carries privileged state
with an ActBatch on keys.act(run, "expert", worker) (same worker, seq and env_ids); declares
its presence as service "expert" (common/node.py).

It answers every batch, whoever drives the worker: the learner pairs expert actions with the student's
embeddings for DAgger. Batches that lack the state fields, are empty or name a profile it has no expert for
get a logged error (rate-limited) and a counter, never a reply; so do batches that do not decode (counted
under ``malformed`` too, by the node runtime). The service carries on.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np

from vlnav.common import bus, keys
from vlnav.common import task as task_mod
from vlnav.common.messages import ActBatch, MessageError, ObsBatch, decode
from vlnav.common.node import Counters, RateLimitedLog, actor_inbox, open_node, run_actor
from vlnav.services.expert.config import ServeConfig, default_checkpoint
from vlnav.services.expert.policies import Expert, make

log = logging.getLogger(__name__)

ACTOR = "expert"
SERVICE = "expert"
COUNTERS = ("received", "answered", "rejected", "rows")
"""What `vlnav status` shows of the actor, present from the start."""


def run(cfg: ServeConfig, bus_cfg: bus.BusConfig, stop: threading.Event) -> dict[str, Any]:
    """Answer observation batches until ``stop``; returns the final stats (counters, policy)."""
    actor = Actor(cfg)
    actor.preload()  # a broken checkpoint fails here, before the bus opens
    with open_node(
        bus_cfg, cfg.run, SERVICE, cfg.ident, stop=stop, logger=log, counters=(*COUNTERS, "malformed"), info=actor.info
    ) as node:
        # Count and log through the node from here on: its counters are what its presence reports.
        actor.counters, actor.limited = node.counters, node.limited
        log.info(
            "expert %s: policy %s%s on %s",
            cfg.ident,
            cfg.policy,
            " (sampled)" if cfg.sample else "",
            keys.obs_all(cfg.run),
        )
        run_actor(node, ACTOR, "obs", actor.answer_batch, box=actor_inbox(node, "obs", maxsize=cfg.inbox_size))
        stats = node.stats()
    log.info("expert %s stopped: %s", cfg.ident, stats)
    return stats


class Actor:
    """Bus-free core of the service: an ObsBatch (or its bytes) in, an ActBatch (or None) out."""

    def __init__(self, cfg: ServeConfig) -> None:
        self.cfg = cfg
        self._experts: dict[str, Expert] = {}
        self.counters = Counters(COUNTERS)
        self.limited = RateLimitedLog(log)

    def info(self) -> dict[str, Any]:
        """The service's own part of its stats. ``rejected`` counts every batch that got no reply, those
        that did not decode (which the node runtime counts as ``malformed``) included."""
        return {
            "rejected": self.counters["rejected"] + self.counters.get("malformed", 0),
            "policy": self.cfg.policy,
            "sample": self.cfg.sample,
        }

    def preload(self) -> None:
        """Make the expert of every known profile now; raises for an explicit checkpoint that does not load.
        Profiles without a repository checkpoint are only logged: their batches will be rejected."""
        for profile in sorted(task_mod.PROFILES):
            if self.cfg.policy == "ppo" and self.cfg.checkpoint is None and not default_checkpoint(profile).is_file():
                log.warning(
                    "no PPO checkpoint for profile %r (%s): its batches will be rejected",
                    profile,
                    default_checkpoint(profile),
                )
                continue
            self.expert_for(profile)

    def expert_for(self, profile: str) -> Expert:
        """The expert of a profile, made once (PPO: the explicit checkpoint, else that profile's own)."""
        expert = self._experts.get(profile)
        if expert is None:
            expert = make(self.cfg.policy, profile, self.cfg.checkpoint, self.cfg.sample, self.cfg.sample_seed)
            self._experts[profile] = expert
        return expert

    def answer(self, key: str, payload: bytes) -> ActBatch | None:
        """The answer to one encoded batch (counted as received; an undecodable one is rejected)."""
        self.counters["received"] += 1
        try:
            obs = decode(payload, expect=ObsBatch, key=key)
        except MessageError as exc:
            self._reject(key, f"undecodable observation batch: {exc}")
            return None
        return self.answer_batch(key, obs)

    def answer_batch(self, key: str, obs: ObsBatch) -> ActBatch | None:
        """The answer to one decoded batch, or None (rejected: counted and logged)."""
        if obs.state.shape[1] != task_mod.state_dim:
            self._reject(
                key,
                f"state has {obs.state.shape[1]} fields, the expert needs "
                f"{task_mod.state_dim} (common.task.STATE_FIELDS); was the worker "
                f"started without privileged state?",
            )
            return None
        if len(obs.env_ids) == 0:
            # An empty ActBatch cannot travel (zero-size arrays do not pack), and there is nothing to answer.
            self._reject(key, "empty observation batch (no env rows)")
            return None
        try:
            expert = self.expert_for(obs.profile)
        except ValueError as exc:  # unknown profile, or a checkpoint that does not load (CheckpointError)
            self._reject(key, f"no {self.cfg.policy} expert for profile {obs.profile!r}: {exc}")
            return None
        actions = expert.act(obs.state, np.stack([obs.episodes, obs.episode_steps], axis=1))
        self.counters["rows"] += len(obs.env_ids)
        return ActBatch.answering(obs, ACTOR, np.asarray(actions, dtype=np.float32))

    def _reject(self, key: str, reason: str) -> None:
        self.counters["rejected"] += 1
        # Rate-limited: a misconfigured worker sends one bad batch per step.
        self.limited("rejected", logging.ERROR, "rejected batch on %s: %s", key, reason)
        return None
