"""Expert actor service: subscribes keys.obs_all(run); answers every ObsBatch that carries privileged state
with an ActBatch on keys.act(run, "expert", worker) (same worker, seq and env_ids); declares
Presence(service="expert").

It answers every batch, whoever drives the worker: the learner pairs expert actions with the student's
embeddings for DAgger. Batches that do not decode, lack the state fields or name an unknown profile get a
logged error (rate-limited) and a counter, never a reply; the service carries on.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np
import zenoh

from common import bus, keys, task as task_mod
from common.messages import ActBatch, MessageError, ObsBatch, decode
from services.expert.config import ServeConfig, default_checkpoint
from services.expert.policies import Expert, make

log = logging.getLogger(__name__)

ACTOR = "expert"
SERVICE = "expert"
_POLL_S = 0.2  # how often the loop looks at the stop event while no batch arrives


def run(cfg: ServeConfig, bus_cfg: bus.BusConfig, stop: threading.Event) -> dict[str, int]:
    """Answer observation batches until ``stop``; returns the counters."""
    actor = Actor(cfg)
    actor.preload()  # a broken checkpoint fails here, before the bus opens
    with bus.open_session(bus_cfg) as session:
        presence = bus.Presence(session, cfg.run, SERVICE, cfg.ident, stats=actor.stats)
        inbox = bus.Inbox(session, keys.obs_all(cfg.run), maxsize=cfg.inbox_size, overflow="block")
        publishers: dict[str, zenoh.Publisher] = {}
        log.info("expert %s: policy %s%s on %s", cfg.ident, cfg.policy, " (sampled)" if cfg.sample else "",
                 keys.obs_all(cfg.run))
        try:
            while not stop.is_set():
                item = inbox.get(timeout=_POLL_S)
                if item is None:
                    continue
                reply = actor.answer(item.key, item.payload)
                if reply is None:
                    continue
                pub = publishers.get(reply.worker)
                if pub is None:
                    pub = publishers[reply.worker] = bus.declare_publisher(
                        session, keys.act(cfg.run, ACTOR, reply.worker))
                pub.put(reply.encode())
                actor.counters["answered"] += 1
        finally:
            inbox.close()
            for pub in publishers.values():
                pub.undeclare()
            presence.close()
    log.info("expert %s stopped: %s", cfg.ident, actor.stats())
    return actor.stats()


class Actor:
    """Bus-free core of the service: bytes of an ObsBatch in, an ActBatch (or None) out."""

    def __init__(self, cfg: ServeConfig) -> None:
        self.cfg = cfg
        self._experts: dict[str, Expert] = {}
        self.counters = {"received": 0, "answered": 0, "rejected": 0, "rows": 0}

    def stats(self) -> dict[str, Any]:
        return {**self.counters, "policy": self.cfg.policy, "sample": self.cfg.sample}

    def preload(self) -> None:
        """Make the expert of every known profile now; raises for an explicit checkpoint that does not load.
        Profiles without a repository checkpoint are only logged: their batches will be rejected."""
        for profile in sorted(task_mod.PROFILES):
            if self.cfg.policy == "ppo" and self.cfg.checkpoint is None and not default_checkpoint(profile).is_file():
                log.warning("no PPO checkpoint for profile %r (%s): its batches will be rejected",
                            profile, default_checkpoint(profile))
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
        self.counters["received"] += 1
        try:
            obs = decode(payload, expect=ObsBatch)
        except MessageError as exc:
            return self._reject(key, f"undecodable observation batch: {exc}")
        assert isinstance(obs, ObsBatch)
        if obs.state.shape[1] != task_mod.state_dim:
            return self._reject(key, f"state has {obs.state.shape[1]} fields, the expert needs "
                                     f"{task_mod.state_dim} (common.task.STATE_FIELDS); was the worker "
                                     f"started without privileged state?")
        if len(obs.env_ids) == 0:
            # An empty ActBatch cannot travel (zero-size arrays do not pack), and there is nothing to answer.
            return self._reject(key, "empty observation batch (no env rows)")
        try:
            expert = self.expert_for(obs.profile)
        except (ValueError, FileNotFoundError) as exc:
            return self._reject(key, f"no {self.cfg.policy} expert for profile {obs.profile!r}: {exc}")
        actions = expert.act(obs.state)
        self.counters["rows"] += len(obs.env_ids)
        return ActBatch(run=obs.run, worker=obs.worker, seq=obs.seq, actor=ACTOR, env_ids=obs.env_ids.copy(),
                        actions=np.asarray(actions, dtype=np.float32))

    def _reject(self, key: str, reason: str) -> None:
        self.counters["rejected"] += 1
        n = self.counters["rejected"]
        # Rate-limited: a misconfigured worker sends one bad batch per step.
        if n <= 10 or n % 100 == 0:
            log.error("rejected batch on %s (%d rejected so far): %s", key, n, reason)
        return None
