"""Zenoh TLS and user/password authentication between real processes on loopback (common/security.py).

A CA and a router certificate are made by the test with the openssl command; a `vlnav router` listens on
tls/127.0.0.1:PORT with a credentials dictionary, and `vlnav status` processes connect with or without the
right CA, credentials and client certificates.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from vlnav.common import bus, security

pytestmark = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="needs the openssl command (apt-get install openssl)"
)

VLNAV = [str(Path(sys.executable).with_name("vlnav"))]
ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "VLNAV_CONNECT_TIMEOUT_S": "2"}  # refused clients give up fast
for k in ("VLNAV_MODE", "VLNAV_CONNECT", "VLNAV_LISTEN", "VLNAV_ZENOH_CONFIG"):
    ENV.pop(k, None)


def status(config: Path | None, endpoint: str, run: str) -> subprocess.CompletedProcess:
    args = [*VLNAV, "status", "--json", "--mode", "client", "--connect", endpoint, "--run", run, "--timeout-s", "1"]
    if config is not None:
        args += ["--zenoh-config", str(config)]
    return subprocess.run(args, capture_output=True, text=True, timeout=60, env=ENV, cwd=ROOT)


def services_seen(done: subprocess.CompletedProcess) -> list[str]:
    assert done.returncode == 0, done.stderr
    return sorted(f"{r['service']}/{r['id']}" for r in json.loads(done.stdout))


def _password_router(tmp_path: Path, server, creds: Path) -> tuple[str, str, Path]:
    """A free tls/ endpoint, its port, and the config of a router listening there with ``creds``."""
    endpoint = bus.free_tcp_endpoint().replace("tcp/", "tls/")
    rsec = security.Security(
        str(server.ca_certificate), str(server.certificate), str(server.private_key), credentials_file=str(creds)
    )
    return endpoint, endpoint.rsplit(":", 1)[1], security.write_config(tmp_path / "router.json5", rsec, "router")


class Router:
    def __init__(self, config: Path, endpoint: str, run: str, log: Path) -> None:
        self.log = log.open("w")
        self.proc = subprocess.Popen(
            [*VLNAV, "router", "--zenoh-config", str(config), "--listen", endpoint, "--run", run],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=ENV,
            cwd=ROOT,
        )

    def wait_up(self, log: Path, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while "router up" not in log.read_text():
            assert self.proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline, "router did not start: " + log.read_text()
            time.sleep(0.1)

    def stop(self) -> int:
        self.proc.terminate()
        try:
            return self.proc.wait(timeout=20)
        finally:
            self.log.close()


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    server = security.make_pki(d, names=("localhost",), ips=("127.0.0.1",), stem="router")
    client = security.make_pki(d, names=("student-host",), ips=(), stem="client")  # same CA
    other = security.make_pki(d / "other", names=("localhost",), ips=("127.0.0.1",), stem="router")
    creds = security.write_credentials(d / "credentials.txt", {"alice": "correct horse", "bob": "battery"})
    return d, server, client, other, creds


def test_configs_load_in_zenoh_and_keep_secrets_private(pki):
    d, server, client, _other, creds = pki
    sec = security.Security(
        str(server.ca_certificate),
        str(server.certificate),
        str(server.private_key),
        mutual_tls=True,
        user="alice",
        password="correct horse",
        credentials_file=str(creds),
    )
    path = security.write_config(d / "r.json5", sec, "router", listen=("tls/127.0.0.1:7447",))
    zenoh.Config.from_file(str(path))  # unknown or mistyped keys would raise here
    assert oct(path.stat().st_mode & 0o777) == "0o600" and oct(creds.stat().st_mode & 0o777) == "0o600"
    conf = json.loads(path.read_text())
    assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
    assert conf["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(creds.resolve())
    assert conf["scouting"]["multicast"]["enabled"] is False
    bus.BusConfig(mode="router", listen=("tls/127.0.0.1:7447",), config_file=str(path)).to_zenoh()


def test_bad_settings_are_refused_with_the_value():
    with pytest.raises(ValueError, match="nope.pem"):
        security.Security(ca_certificate="/nope.pem")
    with pytest.raises(ValueError, match="user and password"):
        security.Security(user="alice")
    with pytest.raises(ValueError, match="tcp/127.0.0.1:1"):
        security.zenoh_config(security.Security(ca_certificate=__file__), "client", connect=("tcp/127.0.0.1:1",))
    with pytest.raises(ValueError, match="a:b"):
        security.write_credentials("/tmp/never-written", {"a:b": "x"})


@pytest.mark.slow
def test_tls_with_password_between_real_processes(pki, tmp_path):
    d, server, _client, other, creds = pki
    endpoint, port, rconf = _password_router(tmp_path, server, creds)
    good = security.write_config(
        tmp_path / "good.json5",
        security.Security(str(server.ca_certificate), user="alice", password="correct horse"),
        "client",
    )
    wrong_pw = security.write_config(
        tmp_path / "wrong.json5",
        security.Security(str(server.ca_certificate), user="alice", password="guess"),
        "client",
    )
    no_pw = security.write_config(tmp_path / "nopw.json5", security.Security(str(server.ca_certificate)), "client")
    wrong_ca = security.write_config(
        tmp_path / "wrongca.json5",
        security.Security(str(other.ca_certificate), user="alice", password="correct horse"),
        "client",
    )

    router = Router(rconf, endpoint, "sec", tmp_path / "router.log")
    try:
        router.wait_up(tmp_path / "router.log")
        assert services_seen(status(good, f"tls/localhost:{port}", "sec")) == [f"router/{socket.gethostname()}-{port}"]
        refused = {
            "wrong password": status(wrong_pw, f"tls/localhost:{port}", "sec"),
            "no credentials": status(no_pw, f"tls/localhost:{port}", "sec"),
            "untrusted CA": status(wrong_ca, f"tls/localhost:{port}", "sec"),
            "plain tcp": status(None, f"tcp/127.0.0.1:{port}", "sec"),
        }
        says = {
            "wrong password": "the router does not accept user 'alice' with this password",
            "no credentials": "the router demands a user and password and this config presents none",
            "untrusted CA": "TLS refused: the router's certificate does not verify",
            "plain tcp": "the router speaks TLS there: connect to tls/127.0.0.1",
        }
        for why, done in refused.items():
            assert done.returncode != 0, f"{why}: a session opened: {done.stdout}"
            assert "cannot open a zenoh client session" in done.stderr, (why, done.stderr)
            assert says[why] in done.stderr and len(done.stderr.strip().splitlines()) == 1, (why, done.stderr)
        nothing = status(good, bus.free_tcp_endpoint().replace("tcp/", "tls/"), "sec")
        assert "unreachable: nothing listens there (connection refused)" in nothing.stderr, nothing.stderr
        log = (tmp_path / "router.log").read_text()
        for line in (
            "refused a connection from 127.0.0.1:",
            "wrong user or password",
            "no user/password presented",
            "not TLS: a plain tcp/ client on a tls/ listener",
            "TLS handshake failed",
        ):
            assert line in log, (line, log)
        # The name check: the certificate covers localhost and 127.0.0.1, not other names of the host.
        assert services_seen(status(good, f"tls/127.0.0.1:{port}", "sec")) == [f"router/{socket.gethostname()}-{port}"]
    finally:
        assert router.stop() == 0


def test_mutual_tls_needs_a_client_certificate(pki, tmp_path):
    d, server, client, other, _creds = pki
    endpoint = bus.free_tcp_endpoint().replace("tcp/", "tls/")
    port = endpoint.rsplit(":", 1)[1]
    rconf = security.write_config(
        tmp_path / "router.json5",
        security.Security(
            str(server.ca_certificate), str(server.certificate), str(server.private_key), mutual_tls=True
        ),
        "router",
    )
    with_cert = security.write_config(
        tmp_path / "mtls.json5",
        security.Security(
            str(client.ca_certificate), str(client.certificate), str(client.private_key), mutual_tls=True
        ),
        "client",
    )
    no_cert = security.write_config(tmp_path / "nocert.json5", security.Security(str(server.ca_certificate)), "client")
    # A client certificate of another CA (the client trusts the router; the router does not trust it).
    other_ca_cert = security.write_config(
        tmp_path / "othercert.json5",
        security.Security(str(server.ca_certificate), str(other.certificate), str(other.private_key), mutual_tls=True),
        "client",
    )
    router = Router(rconf, endpoint, "mtls", tmp_path / "router.log")
    try:
        router.wait_up(tmp_path / "router.log")
        assert services_seen(status(with_cert, f"tls/localhost:{port}", "mtls")) == [
            f"router/{socket.gethostname()}-{port}"
        ]
        done = status(no_cert, f"tls/localhost:{port}", "mtls")
        assert done.returncode != 0 and "TLS refused" in done.stderr, done.stderr
        done = status(other_ca_cert, f"tls/localhost:{port}", "mtls")
        assert done.returncode != 0 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert "the router does not accept this client's certificate" in done.stderr, done.stderr
        assert "signed by the CA the router trusts" in done.stderr, done.stderr
        seen = status(with_cert, f"tls/localhost:{port}", "mtls")
        (info,) = json.loads(seen.stdout)
        assert info["stats"]["refused"] >= 2, info  # the certificate-less client and the other CA's, counted
    finally:
        assert router.stop() == 0
    log = (tmp_path / "router.log").read_text()
    assert "the client's certificate is not signed by this router's CA" in log, log
    assert "zenoh: " not in log, log  # every refusal explained, none passed on as zenoh's own line


def test_two_routers_joined_over_tls_carry_a_client_to_the_other_host(pki, tmp_path):
    """The multi-host layout on loopback: router B connects to router A over TLS with a password; a client
    of router B sees router A's presence (liveliness and its info queryable) through the two routers."""
    d, server, _client, _other, creds = pki
    ep_a = bus.free_tcp_endpoint().replace("tcp/", "tls/")
    ep_b = bus.free_tcp_endpoint().replace("tcp/", "tls/")
    port_a, port_b = ep_a.rsplit(":", 1)[1], ep_b.rsplit(":", 1)[1]
    conf_a = security.write_config(
        tmp_path / "router-a.json5",
        security.Security(
            str(server.ca_certificate), str(server.certificate), str(server.private_key), credentials_file=str(creds)
        ),
        "router",
    )
    conf_b = security.write_config(
        tmp_path / "router-b.json5",
        security.Security(
            str(server.ca_certificate),
            str(server.certificate),
            str(server.private_key),
            user="bob",
            password="battery",
            credentials_file=str(creds),
        ),
        "router",
        connect=(f"tls/localhost:{port_a}",),
    )
    client = security.write_config(
        tmp_path / "client.json5",
        security.Security(str(server.ca_certificate), user="alice", password="correct horse"),
        "client",
    )
    a = Router(conf_a, ep_a, "hostA", tmp_path / "a.log")
    b = Router(conf_b, ep_b, "hostB", tmp_path / "b.log")
    try:
        a.wait_up(tmp_path / "a.log")
        b.wait_up(tmp_path / "b.log")
        deadline = time.monotonic() + 20
        while True:
            seen = services_seen(status(client, f"tls/localhost:{port_b}", "*"))
            if len(seen) == 2:
                break
            assert time.monotonic() < deadline, f"the client of router B sees only {seen}"
            time.sleep(0.5)
        done = status(client, f"tls/localhost:{port_b}", "hostA")
        rows = json.loads(done.stdout)
        assert [(r["run"], r["service"]) for r in rows] == [("hostA", "router")] and rows[0]["pid"] == a.proc.pid
    finally:
        assert b.stop() == 0
        assert a.stop() == 0


@pytest.mark.slow
def test_refused_clients_back_off_and_the_router_log_stays_bounded(pki, tmp_path):
    """Five refused client starts (wrong password), each retrying for 8 s: the client backs off (7 tries
    each, where a fixed 0.25 s pause made 32) and the router logs each reason's first lines only."""
    d, server, _client, _other, creds = pki
    endpoint, port, rconf = _password_router(tmp_path, server, creds)
    good = security.write_config(
        tmp_path / "good.json5", security.Security(str(server.ca_certificate), user="bob", password="battery"), "client"
    )
    wrong = security.write_config(
        tmp_path / "wrong.json5", security.Security(str(server.ca_certificate), user="bob", password="x"), "client"
    )
    args = [*VLNAV, "status", "--mode", "client", "--connect", f"tls/localhost:{port}", "--zenoh-config", str(wrong)]
    router = Router(rconf, endpoint, "flood", tmp_path / "router.log")
    try:
        router.wait_up(tmp_path / "router.log")
        env = {**ENV, "VLNAV_CONNECT_TIMEOUT_S": "8"}
        starts = [subprocess.Popen(args, env=env, cwd=ROOT, stderr=subprocess.PIPE, text=True) for _ in range(5)]
        for proc in starts:
            _out, err = proc.communicate(timeout=60)
            assert proc.returncode != 0 and "does not accept user 'bob'" in err, err
        (info,) = json.loads(status(good, f"tls/localhost:{port}", "flood").stdout)
    finally:
        assert router.stop() == 0
    # 7 tries each (0, 0.25, 0.75, 1.75, 3.75, 5.75, 7.75 s) and the probe that explains the last one.
    assert 5 <= info["stats"]["refused"] <= 5 * 8, info
    lines = [ln for ln in (tmp_path / "router.log").read_text().splitlines() if "refused a connection" in ln]
    assert 5 <= len(lines) <= 11, lines  # the first 10 of the reason, then one in a hundred


def test_a_tls_endpoint_without_tls_settings_says_so():
    endpoint = bus.free_tcp_endpoint().replace("tcp/", "tls/")
    done = subprocess.run(
        [*VLNAV, "status", "--connect", endpoint], capture_output=True, text=True, timeout=60, env=ENV, cwd=ROOT
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == (
        f"error: {endpoint}: a TLS endpoint needs TLS settings (the CA that signed the router's certificate): "
        "pass --zenoh-config FILE (or VLNAV_ZENOH_CONFIG) made by `vlnav tls config` (docs/deployment.md)"
    )
