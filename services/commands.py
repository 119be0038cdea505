"""Top-level tools of `vlnav`: `status`, `router` and `tls` (certificates, credentials and zenoh configs)."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field

import typer

from vlnav.common import bus, security
from vlnav.common.cli import Command, Invocation
from vlnav.common.config import opt
from vlnav.common.errors import UserError


@dataclass(frozen=True)
class StatusConfig:
    """List the live services of a run (liveliness tokens, joined with each service's identity and counters)."""

    run: str = "*"
    """Run to list; * for every run."""
    as_json: bool = field(default=False, metadata=opt(flag="--json"))
    """Print JSON instead of a table."""
    timeout_s: float = 1.0
    """How long to wait for answers."""


def status(cfg: StatusConfig, inv: Invocation) -> None:
    from vlnav.services import status as status_mod

    assert inv.bus is not None
    closed = status_mod.nothing_listens(inv.bus)
    if closed:
        typer.echo(
            status_mod.render([], True)
            if cfg.as_json
            else f"no live vlnav services: nothing listens at {', '.join(closed)} (start `vlnav router`, or see --connect)"
        )
        return
    # alone_ok: finding nobody is this command's answer, not a problem to wait and warn about.
    with bus.open_session(inv.bus, alone_ok=True) as session:
        rows = status_mod.collect(session, cfg.run, cfg.timeout_s)
    typer.echo(status_mod.render(rows, cfg.as_json))


@dataclass(frozen=True)
class RouterConfig:
    """Run a zenoh router (a Python session in router mode) that clients of a cluster connect to."""

    listen: tuple[str, ...] = ()
    """Endpoint to listen on (repeatable), e.g. tls/0.0.0.0:7447; replaces the config file's. Default: the
    file's listen endpoints, else tcp/127.0.0.1:7447 (this host only)."""
    run: str = "default"
    """Run name under which the router announces itself (env VLNAV_RUN)."""
    zenoh_config: str | None = None
    """JSON5 zenoh config file applied first (TLS, auth). Env VLNAV_ZENOH_CONFIG."""
    insecure: bool = False
    """Allow a plain-TCP listener that other hosts can reach although TLS or passwords are configured
    (passwords and data would cross the network in the clear)."""
    id: str = ""
    """Id it announces (`vlnav status` lists it as router/<id>); default: this host's name and its first
    listen port (e.g. hostA-7447), so the routers of a cluster, one per host, differ."""


def router(cfg: RouterConfig, inv: Invocation) -> None:
    from vlnav.services import router as router_mod

    try:
        bus_cfg = bus.BusConfig.from_env(mode="router", listen=cfg.listen, config_file=cfg.zenoh_config)
        # A router dials only what its config file names (routers of other hosts), never VLNAV_CONNECT,
        # which a cluster's environment sets for its clients.
        bus_cfg = dataclasses.replace(bus_cfg, connect=())
    except ValueError as exc:
        raise UserError(str(exc)) from None
    exposed = bus_cfg.exposed_plain_listeners()
    if bus_cfg.secured and exposed and not cfg.insecure:
        raise UserError(
            f"refusing to listen on {', '.join(exposed)}: plain TCP that other hosts reach, while TLS or "
            "passwords are configured; listen on tls/HOST:PORT (or a loopback address), or pass --insecure"
        )
    router_mod.run(bus_cfg, inv.stop, run_name=cfg.run, ident=cfg.id or router_mod.default_id(bus_cfg))


# --- vlnav tls ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PkiConfig:
    """Make a throw-away CA and a certificate signed by it (openssl): for tests and first set-ups."""

    directory: str = field(metadata=opt(positional=True))
    """Folder for ca.pem, ca.key, <stem>.pem and <stem>.key (an existing CA there is reused)."""
    name: tuple[str, ...] = ()
    """DNS name the certificate covers (repeatable; default localhost)."""
    ip: tuple[str, ...] = ()
    """IP address the certificate covers (repeatable)."""
    stem: str = "router"
    """File stem of the certificate and key."""


def tls_pki(cfg: PkiConfig, inv: Invocation) -> None:
    pki = security.make_pki(cfg.directory, cfg.name or ("localhost",), cfg.ip, cfg.stem)
    typer.echo(f"{pki.ca_certificate}\n{pki.certificate}\n{pki.private_key}")


@dataclass(frozen=True)
class TlsConfigConfig:
    """Write a zenoh JSON5 config for one role (TLS and/or user/password), readable by its owner only."""

    out: str = field(metadata=opt(positional=True))
    """The config file to write."""
    role: str = field(default="client", metadata=opt(choices=security.ROLES))
    """Which side this process is."""
    ca: str = ""
    """CA certificate (PEM)."""
    cert: str = ""
    """This process's certificate (PEM)."""
    key: str = ""
    """Its private key (PEM)."""
    mtls: bool = False
    """Mutual TLS: the listener also demands a client certificate signed by the CA."""
    user: str = ""
    """User name presented (user/password authentication)."""
    password: str = field(default="", metadata=opt(envvar="VLNAV_ZENOH_PASSWORD"))
    """Password of --user (default: $VLNAV_ZENOH_PASSWORD, which keeps it out of the process list)."""
    credentials: str = ""
    """A listener's dictionary file of accepted user:password lines."""
    listen: tuple[str, ...] = ()
    """Endpoint written into the file's listen list (repeatable)."""
    connect: tuple[str, ...] = ()
    """Endpoint written into the file's connect list (repeatable)."""


def tls_config(cfg: TlsConfigConfig, inv: Invocation) -> None:
    sec = security.Security(
        ca_certificate=cfg.ca,
        certificate=cfg.cert,
        private_key=cfg.key,
        mutual_tls=cfg.mtls,
        user=cfg.user,
        password=cfg.password or os.environ.get("VLNAV_ZENOH_PASSWORD", ""),
        credentials_file=cfg.credentials,
    )
    typer.echo(str(security.write_config(cfg.out, sec, cfg.role, cfg.listen, cfg.connect)))


@dataclass(frozen=True)
class CredentialsConfig:
    """Write a router's dictionary file of accepted users from USER=PASSWORD pairs (owner-readable only)."""

    out: str = field(metadata=opt(positional=True))
    """The dictionary file to write."""
    pairs: tuple[str, ...] = field(metadata=opt(positional=True))
    """USER=PASSWORD pairs."""


def tls_credentials(cfg: CredentialsConfig, inv: Invocation) -> None:
    users = dict(pair.split("=", 1) for pair in cfg.pairs if "=" in pair)
    if len(users) != len(cfg.pairs):
        raise UserError(f"pairs must look like USER=PASSWORD, got {list(cfg.pairs)!r}")
    typer.echo(str(security.write_credentials(cfg.out, users)))


COMMANDS = (
    Command("status", StatusConfig, status, log_level="warning"),
    Command("router", RouterConfig, router, bus=False),
    Command("pki", PkiConfig, tls_pki, group="tls", bus=False, log_level="warning"),
    Command("config", TlsConfigConfig, tls_config, group="tls", bus=False, log_level="warning"),
    Command("credentials", CredentialsConfig, tls_credentials, group="tls", bus=False, log_level="warning"),
)
