"""Zenoh TLS and user/password authentication for vlnav, as JSON5 config files every service accepts.

Every `vlnav` command takes ``--zenoh-config FILE`` (or ``VLNAV_ZENOH_CONFIG``); common/bus.py applies the file
first and the CLI's mode/listen/connect on top. This module writes such files:

- TLS: the router listens on ``tls/HOST:PORT`` with a certificate signed by a CA; clients connect to
  ``tls/HOST:PORT`` and check that certificate against the CA (and its name against HOST). With
  ``mutual_tls`` the router also asks clients for a certificate signed by the same CA.
- User/password: the router holds a dictionary file of ``user:password`` lines and refuses sessions that do
  not present one of them; each client presents its user and password.

    vlnav tls pki DIR --name router --name localhost --ip 127.0.0.1   # test/dev certificates
    vlnav tls config OUT.json5 --role router --ca DIR/ca.pem --cert DIR/router.pem \\
        --key DIR/router.key --credentials DIR/credentials.txt
    vlnav tls config OUT.json5 --role client --ca DIR/ca.pem --user alice --password ...

Remember that CLI endpoints override the file's: with TLS, pass ``--connect tls/...`` (compose.yaml does it
through VLNAV_PROTO). See docs/deployment.md.
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROLES = ("router", "client", "peer")


@dataclass(frozen=True)
class Security:
    """What one process needs to join a secured bus."""

    ca_certificate: str = ""
    """PEM file of the CA that signed the router's (and, with mutual_tls, the clients') certificates."""
    certificate: str = ""
    """PEM certificate this process presents: required to listen on tls/, and for clients under mutual_tls."""
    private_key: str = ""
    """PEM private key of ``certificate``."""
    mutual_tls: bool = False
    """The listener also demands a client certificate signed by the CA."""
    verify_name: bool = True
    """Clients check that the router's certificate names the host they connect to."""
    user: str = ""
    """User name this process presents (user/password authentication)."""
    password: str = ""
    """Password of ``user``."""
    credentials_file: str = ""
    """A listener's dictionary of accepted ``user:password`` lines; sessions without a match are refused."""

    def __post_init__(self) -> None:
        for name in ("ca_certificate", "certificate", "private_key", "credentials_file"):
            path = getattr(self, name)
            if path and not Path(path).is_file():
                raise ValueError(f"{name} file not found: {path!r}")
        if bool(self.certificate) != bool(self.private_key):
            raise ValueError(
                f"certificate and private_key go together, got certificate={self.certificate!r}, "
                f"private_key={self.private_key!r}"
            )
        if bool(self.user) != bool(self.password):
            raise ValueError(
                f"user and password go together, got user={self.user!r} and "
                f"{'a password' if self.password else 'no password'}"
            )
        if ":" in self.user:
            raise ValueError(f"user must not contain ':' (the dictionary file separator), got {self.user!r}")

    @property
    def tls(self) -> bool:
        return bool(self.ca_certificate or self.certificate)


def zenoh_config(
    sec: Security, role: str, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()
) -> dict[str, Any]:
    """The zenoh config (as a dict) of a ``role`` process with these security settings.

    Multicast scouting stays off: a secured cluster names its endpoints.
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if role == "router" and sec.tls and not sec.certificate:
        raise ValueError("a router listening on tls/ needs certificate and private_key")
    if role == "client" and sec.mutual_tls and not sec.certificate:
        raise ValueError("under mutual_tls a client needs certificate and private_key")
    for ep in (*listen, *connect):
        if sec.tls and not ep.startswith(("tls/", "quic/")):
            raise ValueError(f"with TLS settings every endpoint should be tls/HOST:PORT, got {ep!r}")
    conf: dict[str, Any] = {"mode": role, "scouting": {"multicast": {"enabled": False}}}
    if listen:
        conf["listen"] = {"endpoints": list(listen)}
    if connect:
        conf["connect"] = {"endpoints": list(connect)}
    transport: dict[str, Any] = {}
    if sec.tls:
        tls: dict[str, Any] = {"enable_mtls": sec.mutual_tls, "verify_name_on_connect": sec.verify_name}
        if sec.ca_certificate:
            tls["root_ca_certificate"] = _abs(sec.ca_certificate)
        if sec.certificate:
            # The same identity serves both directions: routers of several hosts connect to each other.
            tls.update(
                listen_certificate=_abs(sec.certificate),
                listen_private_key=_abs(sec.private_key),
                connect_certificate=_abs(sec.certificate),
                connect_private_key=_abs(sec.private_key),
            )
        transport["link"] = {"tls": tls}
    if sec.user or sec.credentials_file:
        usrpwd: dict[str, Any] = {}
        if sec.user:
            usrpwd.update(user=sec.user, password=sec.password)
        if sec.credentials_file:
            usrpwd["dictionary_file"] = _abs(sec.credentials_file)
        transport["auth"] = {"usrpwd": usrpwd}
    if transport:
        conf["transport"] = transport
    return conf


def write_config(
    path: str | Path, sec: Security, role: str, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()
) -> Path:
    """Write the JSON5 (plain JSON is valid JSON5) config file; readable by its owner only (it may hold a
    password). The result loads with zenoh.Config.from_file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(zenoh_config(sec, role, listen, connect), indent=2) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def write_credentials(path: str | Path, users: dict[str, str]) -> Path:
    """A router's dictionary file: one ``user:password`` line per accepted user, owner-readable only."""
    for user, password in users.items():
        if not user or ":" in user or "\n" in user + password or not password:
            raise ValueError(f"bad credentials entry for user {user!r}: non-empty, no ':' in the user, no newlines")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("".join(f"{u}:{p}\n" for u, p in users.items()))
    return path


@dataclass(frozen=True)
class Pki:
    """Files of a small CA and one certificate it signed."""

    ca_certificate: Path
    certificate: Path
    private_key: Path


_NEW_EC_KEY = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout")
"""openssl req arguments for a new unencrypted P-256 key, written to the path that follows."""


def make_pki(
    directory: str | Path,
    names: tuple[str, ...] = ("localhost",),
    ips: tuple[str, ...] = ("127.0.0.1",),
    stem: str = "router",
    days: int = 30,
) -> Pki:
    """A throw-away CA (ca.pem, ca.key) and a certificate ``<stem>.pem``/``<stem>.key`` for ``names`` and
    ``ips``, made with the ``openssl`` command (P-256 keys). For tests and first set-ups, not a real PKI:
    the CA key lies beside the certificates. An existing CA in ``directory`` is reused, so several
    certificates (a router per host) can share one CA."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ca, ca_key = d / "ca.pem", d / "ca.key"
    if not ca.is_file():
        _openssl(
            "req",
            "-x509",
            *_NEW_EC_KEY,
            ca_key,
            "-out",
            ca,
            "-days",
            str(days),
            "-subj",
            "/CN=vlnav cluster CA",
            "-addext",
            "basicConstraints=critical,CA:TRUE",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
        )
    key, csr, cert, ext = d / f"{stem}.key", d / f"{stem}.csr", d / f"{stem}.pem", d / f"{stem}.ext"
    _openssl(
        "req",
        *_NEW_EC_KEY,
        key,
        "-out",
        csr,
        "-subj",
        f"/CN={names[0] if names else stem}",
    )
    san = ",".join([f"DNS:{n}" for n in names] + [f"IP:{i}" for i in ips])
    ext.write_text(
        f"subjectAltName={san}\nbasicConstraints=critical,CA:FALSE\n"
        "keyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n"
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        csr,
        "-CA",
        ca,
        "-CAkey",
        ca_key,
        "-CAcreateserial",
        "-out",
        cert,
        "-days",
        str(days),
        "-extfile",
        ext,
    )
    csr.unlink()
    ext.unlink()
    for p in (key, ca_key):
        p.chmod(0o600)
    return Pki(ca, cert, key)


def _openssl(*args: Any) -> None:
    try:
        done = subprocess.run(["openssl", *map(str, args)], capture_output=True, text=True, timeout=60)
    except FileNotFoundError:
        raise RuntimeError("the openssl command is needed to make certificates (apt-get install openssl)") from None
    if done.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {done.stderr.strip()[-500:]}")


def _abs(path: str) -> str:
    return str(Path(path).resolve())
