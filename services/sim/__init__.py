"""vlnav sim worker: steps the shared MuJoCo env (common.env) and publishes observation batches.

The face of the service (what the rest of vlnav imports, as ``from vlnav.services.sim import SimWorker``):
``SimConfig`` (the worker's settings) and ``parse_overrides`` (``--set key=value`` task overrides), ``SimWorker``
(observe, build and encode an ObsBatch, apply actions; no bus), ``run_sim`` (the `vlnav sim` service loop over a
bus), and the scripted actor: ``ActorConfig``, ``act_for``, ``run_actor``, ``run_echo_encoder``. Names are
imported when first used, so importing this package loads no mujoco, numpy or zenoh.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vlnav.common import faces

if TYPE_CHECKING:
    from vlnav.services.sim.config import SimConfig, parse_overrides
    from vlnav.services.sim.scripted_actor import ActorConfig, act_for, run_actor, run_echo_encoder
    from vlnav.services.sim.service import run as run_sim
    from vlnav.services.sim.worker import SimWorker

__all__ = [
    "ActorConfig",
    "SimConfig",
    "SimWorker",
    "act_for",
    "parse_overrides",
    "run_actor",
    "run_echo_encoder",
    "run_sim",
]

_WHERE = {
    "SimConfig": "config",
    "parse_overrides": "config",
    "ActorConfig": "scripted_actor",
    "act_for": "scripted_actor",
    "run_actor": "scripted_actor",
    "run_echo_encoder": "scripted_actor",
    "run_sim": "service:run",
    "SimWorker": "worker",
}

__getattr__, __dir__ = faces.lazy(__name__, _WHERE)
