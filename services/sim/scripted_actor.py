"""Scripted stand-ins for the other services, so a sim worker can be driven, tested and benchmarked alone.

* ``run_actor``: subscribes keys.obs_all(run) (or keys.emb_all(run)) and answers every batch with an ActBatch
  on keys.act(run, actor, worker): constant wheel commands, or a pursuit controller on the privileged state.
* ``run_echo_encoder``: an "encoder" replica that answers each observation batch routed to it with a tiny
  EmbBatch (mean colour of each image): enough to exercise routing, flow control and re-publishing.

Both declare their subscriber before their liveliness token, so a worker that sees the token can rely on
being heard.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from common import bus, keys, task as task_mod
from common.messages import ActBatch, EmbBatch, MessageError, ObsBatch, decode

logger = logging.getLogger(__name__)

POLICIES = ("constant", "pursuit")

_FWD = task_mod.STATE_INDEX["goal_forward_m"]
_LEFT = task_mod.STATE_INDEX["goal_left_m"]


@dataclass(frozen=True)
class ActorConfig:
    """A scripted actor."""

    run: str = "default"
    """Run name."""
    actor: str = "expert"
    """Actor name: answers go to keys.act(run, actor, worker); also its liveliness service kind."""
    policy: str = "pursuit"
    """'constant' (always ``constant_action``) or 'pursuit' (turn towards the goal, then drive)."""
    constant_action: tuple[float, float] = (1.0, 1.0)
    """Left and right wheel command of the constant policy, each in [-1, 1]."""
    source: str = "obs"
    """'obs' answers observation batches (like the expert), 'emb' answers embedding batches (like the
    student; the pursuit policy needs state, so it then falls back to constant)."""
    ident: str = "scripted"
    """Id of the liveliness token."""
    latency_ms: float = 0.0
    """Each batch is answered this long after it arrived, without holding up the next one: stands in for
    a remote policy's or encoder's latency (benchmarks of double buffering)."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run")
        keys.chunk(self.actor, "actor")
        keys.chunk(self.ident, "ident")
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.source not in ("obs", "emb"):
            raise ValueError(f"source must be obs or emb, got {self.source!r}")
        if len(self.constant_action) != 2 or not all(-1.0 <= float(a) <= 1.0 for a in self.constant_action):
            raise ValueError(f"constant_action must be two numbers in [-1, 1], got {self.constant_action!r}")
        if not (isinstance(self.latency_ms, (int, float)) and 0.0 <= self.latency_ms < 60_000):
            raise ValueError(f"latency_ms must be in [0, 60000), got {self.latency_ms!r}")


def pursuit(state: np.ndarray) -> np.ndarray:
    """Wheel commands [n, 2] that turn the robot towards its goal and drive there (privileged state in)."""
    bearing = np.arctan2(state[:, _LEFT], state[:, _FWD])
    turn = np.clip(2.0 * bearing, -1.0, 1.0)
    # Slow down while the goal is off to the side so the robot turns on the spot instead of circling.
    forward = np.clip(1.0 - np.abs(bearing) / (math.pi / 4), 0.0, 1.0)
    return np.clip(np.stack([forward - turn, forward + turn], axis=1), -1.0, 1.0).astype(np.float32)


def act_for(cfg: ActorConfig, msg: ObsBatch | EmbBatch) -> ActBatch:
    """The answer of the scripted policy to one batch."""
    n = len(msg.env_ids)
    if cfg.policy == "pursuit" and isinstance(msg, ObsBatch):
        actions = pursuit(np.asarray(msg.state, dtype=np.float64))
    else:
        actions = np.tile(np.asarray(cfg.constant_action, dtype=np.float32), (n, 1))
    return ActBatch(run=msg.run, worker=msg.worker, seq=msg.seq, actor=cfg.actor,
                    env_ids=np.asarray(msg.env_ids), actions=actions)


def run_actor(cfg: ActorConfig, bus_cfg: bus.BusConfig, stop: threading.Event) -> dict[str, int]:
    """Answer batches until ``stop``; returns counters."""
    counts = {"answered": 0, "malformed": 0}
    expect = ObsBatch if cfg.source == "obs" else EmbBatch
    key = keys.obs_all(cfg.run) if cfg.source == "obs" else keys.emb_all(cfg.run)
    with bus.open_session(bus_cfg) as session:
        inbox = bus.Inbox(session, key)
        presence = bus.Presence(session, cfg.run, cfg.actor, cfg.ident, stats=lambda: dict(counts))
        publishers: dict[str, object] = {}
        due: list[tuple[float, int, ActBatch]] = []  # answers held back by latency_ms, soonest first
        tick = itertools.count()  # tie-break: ActBatch does not order

        def send(answer: ActBatch) -> None:
            pub = publishers.get(answer.worker)
            if pub is None:
                pub = publishers[answer.worker] = bus.declare_publisher(session, keys.act(cfg.run, cfg.actor, answer.worker))
            pub.put(answer.encode())
            counts["answered"] += 1

        try:
            while not stop.is_set():
                while due and due[0][0] <= time.monotonic():
                    send(heapq.heappop(due)[2])
                wait_s = min(max(due[0][0] - time.monotonic(), 0.0), 0.2) if due else 0.2
                item = inbox.get(timeout=wait_s)
                if item is None:
                    continue
                try:
                    msg = decode(item.payload, expect=expect)
                except MessageError as exc:
                    counts["malformed"] += 1
                    logger.warning("malformed %s on %s: %s", cfg.source, item.key, exc)
                    continue
                answer = act_for(cfg, msg)
                if cfg.latency_ms:
                    heapq.heappush(due, (time.monotonic() + cfg.latency_ms / 1000.0, next(tick), answer))
                else:
                    send(answer)
        finally:
            inbox.close()
            presence.close()
            for pub in publishers.values():
                pub.undeclare()
    return counts


def run_echo_encoder(run: str, ident: str, bus_cfg: bus.BusConfig, stop: threading.Event) -> dict[str, int]:
    """A stand-in encoder replica ``ident``: answers each batch routed to it with its images' mean colour."""
    counts = {"encoded": 0, "malformed": 0}
    with bus.open_session(bus_cfg) as session:
        inbox = bus.Inbox(session, keys.obs_for_encoder(run, ident))
        presence = bus.Presence(session, run, "encoder", ident, stats=lambda: dict(counts))
        publishers: dict[str, object] = {}
        try:
            while not stop.is_set():
                item = inbox.get(timeout=0.2)
                if item is None:
                    continue
                try:
                    msg = decode(item.payload, expect=ObsBatch)
                except MessageError as exc:
                    counts["malformed"] += 1
                    logger.warning("malformed obs on %s: %s", item.key, exc)
                    continue
                if msg.images is None:
                    emb = np.zeros((len(msg.env_ids), 3), dtype=np.float32)
                else:
                    emb = msg.images.reshape(len(msg.env_ids), -1, 3).mean(axis=1).astype(np.float32) / 255.0
                out = EmbBatch(run=run, worker=msg.worker, seq=msg.seq, encoder=ident, model="echo", kind="image",
                               env_ids=msg.env_ids, episodes=msg.episodes, episode_steps=msg.episode_steps,
                               emb=emb, t_obs_ns=msg.t_ns)
                pub = publishers.get(msg.worker)
                if pub is None:
                    pub = publishers[msg.worker] = bus.declare_publisher(session, keys.emb(run, msg.worker))
                pub.put(out.encode())
                counts["encoded"] += 1
        finally:
            inbox.close()
            presence.close()
            for pub in publishers.values():
                pub.undeclare()
    return counts
