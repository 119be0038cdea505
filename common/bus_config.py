"""How a service joins the bus: its settings (:class:`BusConfig`), what a zenoh config file says, endpoints.

Settings come, in rising priority, from defaults, ``VLNAV_*`` environment variables, an optional JSON5 zenoh
config file, and CLI options. Listening is loopback-only unless an endpoint is named (:data:`DEFAULT_LISTEN`;
why: vlnav.common.bus). Imported through :mod:`vlnav.common.bus`, the bus's public face.
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

MODES = ("peer", "client", "router")

DEFAULT_LISTEN = {"peer": ("tcp/127.0.0.1:0",), "router": ("tcp/127.0.0.1:7447",), "client": ()}
"""Where each mode listens when neither the options nor the config file name endpoints: loopback only."""

_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")
_SECURE_PROTOCOLS = ("tls", "quic")


@dataclass(frozen=True)
class FileSettings:
    """What a zenoh config file says about the settings vlnav also sets (None: the file leaves it to zenoh)."""

    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    tls: bool = False
    """The file configures TLS (a CA or a certificate)."""
    auth: bool = False
    """The file configures user/password authentication (a user, or a listener's dictionary)."""
    user: str = ""
    ca: str = ""
    """The CA a client checks the router's certificate against."""
    cert: str = ""
    """The certificate this process presents when it connects (mutual TLS)."""
    key: str = ""
    verify_name: bool = True


def _endpoints(raw: Any, mode: str) -> tuple[str, ...] | None:
    """A config's endpoint list: a plain list, or zenoh's per-mode map ({"router": [...], "peer": [...]})."""
    if isinstance(raw, dict):
        raw = raw.get(mode)
    if isinstance(raw, list):
        return tuple(str(e) for e in raw)
    return None


def read_config_file(path: str, mode: str | None = None) -> FileSettings:
    """Parse ``path`` with zenoh's own reader (JSON5, zenoh's validation) and pick out what vlnav needs."""
    try:
        conf = zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh config file {path!r} does not load: {exc}") from None

    def get(key: str) -> Any:
        try:
            return json.loads(conf.get_json(key))
        except (zenoh.ZError, ValueError):
            return None

    # zenoh's default config already holds per-mode listen maps; only a list, or a map the file wrote, counts.
    default_listen = json.loads(zenoh.Config().get_json("listen/endpoints"))
    file_mode = get("mode")
    mode = mode or (file_mode if isinstance(file_mode, str) else None) or "peer"
    raw_listen = get("listen/endpoints")
    tls = get("transport/link/tls") or {}
    usrpwd = get("transport/auth/usrpwd") or {}
    return FileSettings(
        mode=file_mode if isinstance(file_mode, str) else None,
        listen=None if raw_listen == default_listen else _endpoints(raw_listen, mode),
        connect=_endpoints(get("connect/endpoints"), mode) or None,
        tls=bool(tls.get("root_ca_certificate") or tls.get("listen_certificate") or tls.get("connect_certificate")),
        auth=bool(usrpwd.get("user") or usrpwd.get("dictionary_file")),
        user=str(usrpwd.get("user") or ""),
        ca=str(tls.get("root_ca_certificate") or ""),
        cert=str(tls.get("connect_certificate") or ""),
        key=str(tls.get("connect_private_key") or ""),
        verify_name=tls.get("verify_name_on_connect") is not False,
    )


def endpoint_host(endpoint: str) -> tuple[str, str, str]:
    """(protocol, host, port) of ``proto/host:port`` (IPv6 hosts in brackets; a ``#`` tail of options dropped)."""
    proto, _, address = endpoint.partition("/")
    address = address.split("#", 1)[0].split("?", 1)[0]
    host, _, port = address.rpartition(":")
    return proto, host.strip("[]"), port


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether only this host can reach ``endpoint`` (loopback addresses, localhost, unix sockets)."""
    proto, host, _ = endpoint_host(endpoint)
    if proto in _LOCAL_PROTOCOLS:
        return True
    if host == "localhost":
        return True
    try:
        import ipaddress

        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


@dataclass(frozen=True)
class BusConfig:
    """How a service joins the bus."""

    mode: str = ""
    """peer | client | router; empty: the config file's mode, else peer. Clients need a reachable router (they
    fail at open otherwise)."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. tcp/0.0.0.0:7447 or unixsock-stream//tmp/vlnav.sock; empty: the config
    file's, else loopback only (DEFAULT_LISTEN)."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to (a router, or a peer that listens)."""
    multicast: bool = False
    """Multicast scouting: off by default (slow to open, broken in containers and CI)."""
    gossip: bool = True
    """Peers tell each other about the peers they know, so a mesh forms from one shared endpoint."""
    shared_memory: bool = True
    """Zero-copy delivery of large payloads between processes on one host."""
    config_file: str | None = None
    """A JSON5 zenoh config file, applied first; the fields above override it."""
    extra: tuple[tuple[str, Any], ...] = field(default=())
    """Extra zenoh config insertions (path, value), e.g. TLS settings (see docs/deployment.md)."""
    connect_timeout_s: float = 30.0
    """How long a client keeps retrying to reach a router at open (services may start before it)."""

    def __post_init__(self) -> None:
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"zenoh config file not found: {self.config_file!r}")
        if not self.mode:
            # Frozen: the resolved mode is written once here, so every reader sees a concrete mode.
            object.__setattr__(self, "mode", self.file.mode or "peer")
        if self.mode not in MODES:
            raise ValueError(f"bus mode must be one of {MODES}, got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if "/" not in ep:
                raise ValueError(f"endpoint must look like tcp/HOST:PORT or unixsock-stream//PATH, got {ep!r}")
        if self.mode == "client" and not self.connect_endpoints():
            raise ValueError("client mode needs at least one --connect endpoint (a router)")
        secure = [ep for ep in (*self.connect, *self.listen) if endpoint_host(ep)[0] in _SECURE_PROTOCOLS]
        if secure and not self.tls_configured:
            # Zenoh would try the handshake without a CA and fail (or, as a peer, open and find nobody).
            raise ValueError(
                f"{secure[0]}: a TLS endpoint needs TLS settings (the CA that signed the router's certificate): "
                "pass --zenoh-config FILE (or VLNAV_ZENOH_CONFIG) made by `vlnav tls config` (docs/deployment.md)"
            )

    @property
    def file(self) -> FileSettings:
        """What the config file says (empty settings without a file)."""
        if self.config_file is None:
            return FileSettings()
        return read_config_file(self.config_file, self.mode or None)

    def listen_endpoints(self) -> tuple[str, ...]:
        """Where this session listens: the options, else the file, else loopback only."""
        if self.listen:
            return self.listen
        from_file = self.file.listen
        return from_file if from_file is not None else DEFAULT_LISTEN[self.mode]

    def connect_endpoints(self) -> tuple[str, ...]:
        return self.connect or self.file.connect or ()

    @property
    def tls_configured(self) -> bool:
        """TLS link settings are configured (file or extra insertions)."""
        return self.file.tls or any(path.startswith("transport/link/tls") for path, _ in self.extra)

    @property
    def secured(self) -> bool:
        """TLS or user/password authentication is configured (file or extra insertions)."""
        f = self.file
        return (
            f.tls or f.auth or any(path.startswith(("transport/link/tls", "transport/auth")) for path, _ in self.extra)
        )

    def exposed_plain_listeners(self) -> list[str]:
        """Listen endpoints that other hosts can reach without TLS (plain tcp/udp/ws on a non-loopback address)."""
        return [
            ep
            for ep in self.listen_endpoints()
            if endpoint_host(ep)[0] not in _SECURE_PROTOCOLS and not is_loopback_endpoint(ep)
        ]

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None, **overrides: Any) -> BusConfig:
        """Defaults, then VLNAV_MODE / VLNAV_LISTEN / VLNAV_CONNECT (comma separated) / VLNAV_MULTICAST /
        VLNAV_ZENOH_CONFIG, then ``overrides`` whose value is not None."""
        env = os.environ if environ is None else environ
        values: dict[str, Any] = {}
        if env.get("VLNAV_MODE"):
            values["mode"] = env["VLNAV_MODE"]
        for name in ("listen", "connect"):
            raw = env.get(f"VLNAV_{name.upper()}")
            if raw:
                values[name] = tuple(e.strip() for e in raw.split(",") if e.strip())
        if env.get("VLNAV_MULTICAST"):
            values["multicast"] = env["VLNAV_MULTICAST"].lower() in ("1", "true", "yes", "on")
        if env.get("VLNAV_ZENOH_CONFIG"):
            values["config_file"] = env["VLNAV_ZENOH_CONFIG"]
        if env.get("VLNAV_CONNECT_TIMEOUT_S"):
            values["connect_timeout_s"] = float(env["VLNAV_CONNECT_TIMEOUT_S"])
        for k, v in overrides.items():
            if v is not None and v != ():
                values[k] = tuple(v) if isinstance(v, list) else v
        return cls(**values)

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        settings: dict[str, Any] = {
            "mode": self.mode,
            "scouting/multicast/enabled": self.multicast,
            "scouting/gossip/enabled": self.gossip,
            "transport/shared_memory/enabled": self.shared_memory,
        }
        # Always a plain list: zenoh's per-mode default map would listen on every interface.
        settings["listen/endpoints"] = list(self.listen_endpoints())
        if self.connect:
            settings["connect/endpoints"] = list(self.connect)
        for path, value in (*settings.items(), *self.extra):
            conf.insert_json5(path, json.dumps(value))
        return conf


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A loopback endpoint on a port that was free a moment ago (tests and the embedded pipeline)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def embedded_config(hub: str, listen_hub: bool = False) -> BusConfig:
    """Peer settings for the embedded pipeline: one process listens on ``hub``, the others connect to it
    and gossip, so every pair of services meets directly with no router."""
    if listen_hub:
        return BusConfig(mode="peer", listen=(hub,), gossip=True)
    return BusConfig(mode="peer", connect=(hub,), listen=("tcp/127.0.0.1:0",), gossip=True)
