"""Key expressions of the vlnav bus: the only place that spells them out.

Every key starts with ``vlnav/<run>/``. Segments that name workers, actors and services must be
plain chunks (no ``/``, ``*``, ``$``, ``?``, ``#``), checked by :func:`chunk`.
"""

from __future__ import annotations

import re

ROOT = "vlnav"
NO_ROUTE = "_"
"""Route chunk of an observation batch that no encoder should encode (no live encoder, or state mode)."""

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def chunk(value: str, what: str = "key chunk") -> str:
    """Return ``value`` if it is a safe single key-expression chunk, else raise ValueError."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"{what} must match [A-Za-z0-9_.-]+, got {value!r}")
    return value


def run_prefix(run: str) -> str:
    return f"{ROOT}/{chunk(run, 'run name')}"


def _any_run_prefix(run: str) -> str:
    """:func:`run_prefix`, or every run's for ``*`` (what discovery across runs subscribes to)."""
    return f"{ROOT}/*" if run == "*" else run_prefix(run)


def obs(run: str, worker: str, route: str = NO_ROUTE) -> str:
    """Observation batches of one sim worker; ``route`` names the one encoder that must encode it."""
    return f"{run_prefix(run)}/obs/{chunk(worker, 'worker id')}/{chunk(route, 'route')}"


def obs_for_encoder(run: str, encoder: str) -> str:
    """What one encoder replica subscribes: every worker's batches routed to it."""
    return f"{run_prefix(run)}/obs/*/{chunk(encoder, 'encoder id')}"


def obs_all(run: str) -> str:
    return f"{run_prefix(run)}/obs/*/*"


def emb(run: str, worker: str) -> str:
    return f"{run_prefix(run)}/emb/{chunk(worker, 'worker id')}"


def emb_all(run: str) -> str:
    return f"{run_prefix(run)}/emb/*"


def act(run: str, actor: str, worker: str) -> str:
    return f"{run_prefix(run)}/act/{chunk(actor, 'actor name')}/{chunk(worker, 'worker id')}"


def act_all(run: str, actor: str = "*") -> str:
    return f"{run_prefix(run)}/act/{actor}/*"


def episode(run: str, worker: str) -> str:
    return f"{run_prefix(run)}/episode/{chunk(worker, 'worker id')}"


def episode_all(run: str) -> str:
    return f"{run_prefix(run)}/episode/*"


def policy(run: str) -> str:
    return f"{run_prefix(run)}/policy"


def alive(run: str, service: str, ident: str) -> str:
    return f"{run_prefix(run)}/alive/{chunk(service, 'service kind')}/{chunk(ident, 'service id')}"


def alive_all(run: str = "*", service: str = "*") -> str:
    return f"{_any_run_prefix(run)}/alive/{service}/*"


def info(run: str, service: str, ident: str) -> str:
    """Queryable answering who a service is and its counters (the liveliness token carries no payload)."""
    return f"{run_prefix(run)}/info/{chunk(service, 'service kind')}/{chunk(ident, 'service id')}"


def info_all(run: str = "*") -> str:
    return f"{_any_run_prefix(run)}/info/*/*"


def recorder_flush(run: str, ident: str) -> str:
    """Queryable of one recorder: answers once what a flush request names is on disk (docs/protocol.md)."""
    return f"{run_prefix(run)}/recorder/{chunk(ident, 'recorder id')}/flush"


def recorder_flush_all(run: str) -> str:
    return f"{run_prefix(run)}/recorder/*/flush"


def everything(run: str) -> str:
    return f"{run_prefix(run)}/**"


def parse(key: str) -> tuple[str, str, list[str]]:
    """Split a vlnav key into (run, topic, remaining chunks); ValueError if it is not one of ours."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"not a vlnav key: {key!r}")
    return parts[1], parts[2], parts[3:]
