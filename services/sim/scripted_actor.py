"""Scripted stand-ins for the other services, so a sim worker can be driven, tested and benchmarked alone.

* ``run_actor``: subscribes keys.obs_all(run) (or keys.emb_all(run)) and answers every batch with an ActBatch
  on keys.act(run, actor, worker): constant wheel commands, or a pursuit controller on the privileged state.
* ``run_echo_encoder``: an "encoder" replica that answers each observation batch routed to it with a tiny
  EmbBatch (mean colour of each image): enough to exercise routing, flow control and re-publishing.

Both declare their subscriber before their liveliness token, so a worker that sees the token can rely on
being heard.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vlnav.common import bus, keys
from vlnav.common import node as node_mod
from vlnav.common import task as task_mod
from vlnav.common.config import opt
from vlnav.common.messages import ActBatch, EmbBatch, ObsBatch
from vlnav.common.pursuit import PursuitExpert

logger = logging.getLogger(__name__)

POLICIES = ("constant", "pursuit")


@dataclass(frozen=True)
class ActorConfig:
    """A scripted actor that drives sim workers without the expert or student (tests, benchmarks)."""

    run: str = "default"
    """Run name."""
    actor: str = "expert"
    """Actor name: answers go to keys.act(run, actor, worker); also its liveliness service kind."""
    policy: str = field(default="pursuit", metadata=opt(choices=POLICIES))
    """'constant' (always ``constant_action``) or 'pursuit' (turn towards the goal, then drive)."""
    constant_action: tuple[float, float] = field(
        default=(1.0, 1.0), metadata=opt(flag="--constant", parse=lambda text: parse_pair(text), cli_type=str)
    )
    """Left,right wheel command of the constant policy, each in [-1, 1], e.g. 1,1."""
    source: str = field(default="obs", metadata=opt(choices=("obs", "emb")))
    """'obs' answers observation batches (like the expert), 'emb' answers embedding batches (like the
    student; the pursuit policy needs state, so it then falls back to constant)."""
    ident: str = field(default="scripted", metadata=opt(flag="--id"))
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


def parse_pair(text: str) -> tuple[float, float]:
    """``"left,right"`` -> two floats."""
    parts = text.split(",")
    try:
        left, right = (float(v) for v in parts)
    except ValueError:
        raise ValueError(f"expected two comma-separated numbers like 1,1, got {text!r}") from None
    return left, right


@functools.cache
def pursuit_for(profile: str) -> PursuitExpert:
    """The shared pursuit controller (common.pursuit) for a task profile; one that this build does not know
    gets the controller that only drives at the goal."""
    try:
        return PursuitExpert(task_mod.get_profile(profile))
    except ValueError:
        return PursuitExpert()


def act_for(cfg: ActorConfig, msg: ObsBatch | EmbBatch) -> ActBatch:
    """The answer of the scripted policy to one batch."""
    n = len(msg.env_ids)
    if cfg.policy == "pursuit" and isinstance(msg, ObsBatch):
        actions = pursuit_for(msg.profile).act(np.asarray(msg.state, dtype=np.float64))
    else:
        actions = np.tile(np.asarray(cfg.constant_action, dtype=np.float32), (n, 1))
    return ActBatch.answering(msg, cfg.actor, actions)


def run_actor(cfg: ActorConfig, bus_cfg: bus.BusConfig, stop: threading.Event) -> dict[str, int]:
    """Answer batches until ``stop``; returns counters."""
    due: list[tuple[float, int, ActBatch]] = []  # answers held back by latency_ms, soonest first
    tick = itertools.count()  # tie-break: ActBatch does not order

    with node_mod.open_node(
        bus_cfg, cfg.run, cfg.actor, cfg.ident, stop=stop, logger=logger, counters=("received", "answered", "malformed")
    ) as node:

        def answer(_key: str, msg: ObsBatch | EmbBatch) -> ActBatch | None:
            reply = act_for(cfg, msg)
            if not cfg.latency_ms:
                return reply
            heapq.heappush(due, (time.monotonic() + cfg.latency_ms / 1000.0, next(tick), reply))
            return None

        def flush_due() -> float | None:
            while due and due[0][0] <= time.monotonic():
                node_mod.send(node, cfg.actor, heapq.heappop(due)[2])
            return due[0][0] - time.monotonic() if due else None

        node_mod.run_actor(node, cfg.actor, cfg.source, answer, idle=flush_due)
        return node.counters.snapshot()


def run_echo_encoder(run: str, ident: str, bus_cfg: bus.BusConfig, stop: threading.Event) -> dict[str, int]:
    """A stand-in encoder replica ``ident``: answers each batch routed to it with its images' mean colour."""
    with node_mod.open_node(
        bus_cfg, run, "encoder", ident, stop=stop, logger=logger, counters=("encoded", "malformed")
    ) as node:
        box = node.inbox(keys.obs_for_encoder(run, ident))
        node.announce()
        for _, msg in node.receive(box, ObsBatch):
            if msg is None:
                continue
            if msg.images is None:
                emb = np.zeros((len(msg.env_ids), 3), dtype=np.float32)
            else:
                emb = msg.images.reshape(len(msg.env_ids), -1, 3).mean(axis=1).astype(np.float32) / 255.0
            out = EmbBatch.answering(msg, emb, encoder=ident, model="echo", kind="image")
            node.put(keys.emb(run, msg.worker), out.encode())
            node.counters["encoded"] += 1
        return node.counters.snapshot()
