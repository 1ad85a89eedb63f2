"""At rest, in transit and at the socket: private database files, TLS, slow clients,
key rotation, and one rule for operator names."""

from __future__ import annotations

import os
import shutil
import socket
import ssl
import stat
import subprocess
import time
from typing import TYPE_CHECKING, Any

import httpx
import pytest

from skylanes.cli import main

from .conftest import FakeClock, add_operators, start_uss
from .helpers import unit_path
from .server import start_server

if TYPE_CHECKING:
    from pathlib import Path


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_the_sqlite_files_are_readable_by_their_owner_only(tmp_path: Path, grid_unit: Any):
    old = os.umask(0o022)  # the usual umask, under which files are made 0644
    try:
        url = f"sqlite:///{tmp_path / 'uss.db'}"
        keys = add_operators(url, {"alice": "operator"})
        with start_uss(url, grid_unit, FakeClock()) as client:
            body = {"path": {"departure": 20, "vertices": unit_path(grid_unit, 0, 1)}}
            headers = {"Authorization": f"Bearer {keys['alice']}"}
            assert client.post("/v1/operations", json=body, headers=headers).status_code == 201
            files = ["uss.db", "uss.db-wal", "uss.db-shm", "uss.db.lock"]
            for name in files:
                assert (tmp_path / name).exists(), name
                assert _mode(tmp_path / name) == 0o600, (name, oct(_mode(tmp_path / name)))
    finally:
        os.umask(old)


def test_a_database_in_a_missing_directory_is_a_one_line_error(tmp_path, capsys):
    db = f"sqlite:///{tmp_path / 'nowhere' / 'o.db'}"
    assert main(["operators", "list", "--db", db]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "o.db" in err


NAMES = [
    "acme-drones",
    "a.b@c_d",
    "with space",
    "tab\tname",
    "esc\x1b[2Jname",
    "é",
    "a" * 127,
    "b" * 129,
]


def test_names_follow_one_rule_in_the_api_and_the_command_line(tmp_path: Path, grid_unit):
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    keys = add_operators(url, {"root": "admin"})
    by_cli = {}
    for name in NAMES:
        code = main(["operators", "add", name, "--db", url])
        assert code in (0, 2), name  # made, or a one-line error
        by_cli[name] = code == 0
    by_api = {}
    with start_uss(url, grid_unit, FakeClock()) as client:
        h = {"Authorization": f"Bearer {keys['root']}"}
        for name in NAMES:  # the same names with a suffix: the CLI's are taken now
            r = client.post("/v1/operators", json={"name": name + "2"}, headers=h)
            assert r.status_code in (201, 422), (name, r.status_code)
            by_api[name] = r.status_code == 201
    assert by_cli == by_api == {n: n in ("acme-drones", "a.b@c_d", "a" * 127) for n in NAMES}


def test_operators_list_escapes_names_stored_before_the_rule(tmp_path: Path, capsys):
    from skylanes.service.db import OperatorRow, make_engine, make_sessionmaker

    url = f"sqlite:///{tmp_path / 'uss.db'}"
    engine = make_engine(url)
    with make_sessionmaker(engine)() as s:
        s.add(OperatorRow(name="evil\x1b[2J", role="operator", key_id="k", key_hash="0" * 64))
        s.commit()
    engine.dispose()
    assert main(["operators", "list", "--db", url]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out
    assert "evil\\x1b[2J" in out


def test_rotate_disable_and_enable_from_the_command_line(tmp_path: Path, grid_unit, capsys):
    import json

    url = f"sqlite:///{tmp_path / 'uss.db'}"
    assert main(["operators", "add", "acme", "--db", url, "--json"]) == 0
    old = json.loads(capsys.readouterr().out)["api_key"]
    assert main(["operators", "rotate-key", "acme", "--db", url, "--json"]) == 0
    new = json.loads(capsys.readouterr().out)["api_key"]
    assert new != old
    assert main(["operators", "rotate-key", "acme", "--db", url]) == 0
    newest = capsys.readouterr().out.strip().splitlines()[-1]
    assert newest.startswith("sky.")
    assert newest != new

    def status(key: str) -> int:
        with start_uss(url, grid_unit, FakeClock()) as client:
            r = client.get("/v1/operators/me", headers={"Authorization": f"Bearer {key}"})
            return int(r.status_code)

    assert (status(old), status(new), status(newest)) == (401, 401, 200)
    assert main(["operators", "disable", "acme", "--db", url]) == 0
    assert "disabled" in capsys.readouterr().out
    assert status(newest) == 401
    assert main(["operators", "enable", "acme", "--db", url]) == 0
    assert status(newest) == 200
    assert main(["operators", "disable", "nobody", "--db", url]) == 2
    assert "no operator named 'nobody'" in capsys.readouterr().err
    assert main(["operators", "rotate-key", "nobody", "--db", url]) == 2


@pytest.mark.parametrize(
    "argv",
    [
        ["--ssl-keyfile", "k.pem"],
        ["--ssl-certfile", "c.pem"],
        ["--ssl-keyfile", "missing.pem", "--ssl-certfile", "missing.pem"],
    ],
)
def test_tls_options_are_checked(argv, capsys):
    assert main(["serve", "grid:2x2:20", "--db", "sqlite://", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--ssl-" in err


def _self_signed(where: Path) -> tuple[Path, Path]:
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("neither the cryptography package nor the openssl command is installed")
    key, cert = where / "key.pem", where / "cert.pem"
    args = ["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=x"]
    subprocess.run(
        [openssl, *args, "-keyout", key, "-out", cert, "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True,
        capture_output=True,
    )
    return key, cert


def test_serve_speaks_tls_with_the_given_certificate(tmp_path: Path):
    key, cert = _self_signed(tmp_path)
    server = start_server(
        f"sqlite:///{tmp_path / 'uss.db'}", ca=cert, ssl_keyfile=key, ssl_certfile=cert
    )
    try:
        verify = ssl.create_default_context(cafile=str(cert))
        r = httpx.get(f"{server.url}/healthz", verify=verify, timeout=5)
        assert r.status_code == 200
        assert server.url.startswith("https://")
        plain = server.url.replace("https://", "http://")
        with pytest.raises(httpx.TransportError):  # no plain HTTP on a TLS port
            httpx.get(f"{plain}/healthz", timeout=5).raise_for_status()
    finally:
        server.stop()


# -- slow clients, against a real server ---------------------------------------------------
SLOW = {
    "SKYLANES_HEADER_TIMEOUT_SECONDS": "1",
    "SKYLANES_BODY_TIMEOUT_SECONDS": "2",
    "SKYLANES_MAX_CONNECTIONS": "6",
}


@pytest.fixture(scope="module")
def slow_server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    where = tmp_path_factory.mktemp("slow")
    url = f"sqlite:///{where / 'uss.db'}"
    keys = add_operators(url, {"alice": "operator"})
    server = start_server(url, env=SLOW)
    try:
        yield server, keys["alice"]
    finally:
        server.stop()


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)
    sock.settimeout(0.2)
    return sock


def _drip(sock: socket.socket, first: bytes, byte: bytes, every: float, within: float) -> bytes:
    """Send ``first``, then ``byte`` every ``every`` s; what the server says (b"" if closed)."""
    sock.sendall(first)
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            data = sock.recv(65536)
        except TimeoutError:
            pass
        else:
            return data if data else b"<closed>"
        try:
            sock.sendall(byte)
        except OSError:  # reset: the server closed it
            return b"<closed>"
        time.sleep(every)
    return b""


def test_a_client_that_sends_its_headers_slowly_is_cut_off(slow_server):
    server, _ = slow_server
    with _connect(server.url) as sock:
        start = time.monotonic()
        said = _drip(sock, b"GET /healthz HTTP/1.1\r\nHost: x\r\n", b"X", 0.3, within=15)
        took = time.monotonic() - start
    assert said, "still connected after 15 s"
    assert b"408" in said or said == b"<closed>"
    assert took < 8


def test_a_connection_that_sends_nothing_is_closed(slow_server):
    server, _ = slow_server
    with _connect(server.url) as sock:
        said = _drip(sock, b"", b"", 0.2, within=15)
    assert said, "still connected after 15 s"


def test_a_body_that_comes_a_byte_at_a_time_is_cut_off(slow_server):
    server, key = slow_server
    head = (
        "POST /v1/operations HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
        f"authorization: Bearer {key}\r\ncontent-length: 1000000\r\n\r\n"
    ).encode()
    with _connect(server.url) as sock:
        start = time.monotonic()
        said = _drip(sock, head, b" ", 0.5, within=15)
        took = time.monotonic() - start
    assert said.startswith(b"HTTP/1.1 408"), said[:200]
    assert took < 8


def test_the_key_is_checked_before_the_body_is_read(slow_server):
    server, key = slow_server
    for auth in ("", "authorization: Bearer sky.0000000000000000.wrong\r\n"):
        head = (
            "POST /v1/operations HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
            f"{auth}content-length: 1000000\r\n\r\n"
        ).encode()
        with _connect(server.url) as sock:
            said = _drip(sock, head, b"", 0.1, within=1.5)  # not a byte of the body
        assert said.startswith(b"HTTP/1.1 401"), (auth, said[:200])
    # with a good key the same request waits for its body
    head = head.replace(b"sky.0000000000000000.wrong", key.encode())
    with _connect(server.url) as sock:
        assert _drip(sock, head, b"", 0.1, within=1.0) == b""


def test_connections_beyond_the_limit_are_refused(slow_server):
    server, _ = slow_server
    held = [_connect(server.url) for _ in range(int(SLOW["SKYLANES_MAX_CONNECTIONS"]))]
    try:
        for sock in held:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # and nothing more, yet
        time.sleep(0.2)
        with _connect(server.url) as sock:
            said = _drip(sock, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n", b"", 0.1, 3)
        assert said.startswith(b"HTTP/1.1 503"), said[:200]
    finally:
        for sock in held:
            sock.close()
    time.sleep(1.5)  # the held ones are gone
    assert httpx.get(f"{server.url}/healthz", timeout=5).status_code == 200
