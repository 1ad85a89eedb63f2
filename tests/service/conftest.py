"""Fixtures of the service tests: a fake clock, SQLite and a real PostgreSQL server.

PostgreSQL: ``SKYLANES_TEST_POSTGRES_URL`` names a server to use; otherwise a throwaway
server is started from the PostgreSQL binaries on this machine (``make test`` installs
them when missing). Without binaries the PostgreSQL cases skip, unless
``SKYLANES_REQUIRE_POSTGRES=1`` (set by ``make test``), which makes them fail instead.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
from fastapi.testclient import TestClient

from skylanes.graph import build_unit_graph, load_map
from skylanes.service import ServiceSettings, create_app, crud
from skylanes.service.db import make_engine, make_sessionmaker

if TYPE_CHECKING:
    from collections.abc import Iterator

EPOCH = dt.datetime(2026, 12, 1, 12, 0, tzinfo=dt.UTC)


@dataclass
class FakeClock:
    """A clock the test moves by hand: ``clock.step = 40`` puts it at step 40 (+0.5)."""

    step_seconds: float = 1.0
    step: float = 10.0

    def __call__(self) -> dt.datetime:
        return EPOCH + dt.timedelta(seconds=(self.step + 0.5) * self.step_seconds)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pg_bin(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    for cand in sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}"), reverse=True):
        return str(cand)
    return None


@contextlib.contextmanager
def throwaway_postgres(*, fsync: bool = False) -> Iterator[str]:
    """A PostgreSQL server of its own in a temporary directory; yields its URL.

    ``fsync=False`` (the tests): the data is thrown away and the skylanes process is what
    the tests kill; a benchmark that measures commits keeps it on.

    Raises
    ------
    FileNotFoundError
        The PostgreSQL binaries (initdb, postgres) are not found.
    """
    initdb, postgres = _pg_bin("initdb"), _pg_bin("postgres")
    if initdb is None or postgres is None:
        msg = "PostgreSQL binaries (initdb, postgres) not found"
        raise FileNotFoundError(msg)
    # without fsync, in memory where the machine has it (a database per test is made and
    # thrown away); with it, on disk, where commits cost what they cost
    shm = Path("/dev/shm")
    in_memory = not fsync and shm.is_dir() and os.access(shm, os.W_OK)
    where = shm if in_memory else Path(tempfile.gettempdir())
    data = Path(tempfile.mkdtemp(prefix="skylanes-pg-", dir=where))
    run_as: list[str] = []
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root
        user = pwd.getpwnam("postgres")
        os.chown(data, user.pw_uid, user.pw_gid)
        run_as = ["runuser", "-u", "postgres", "--"]
    port = _free_port()
    subprocess.run(
        [*run_as, initdb, "-D", str(data / "db"), "-A", "trust", "-U", "postgres", "-E", "UTF8"],
        check=True,
        capture_output=True,
    )
    server = subprocess.Popen(
        [
            *run_as,
            postgres,
            "-D",
            str(data / "db"),
            "-p",
            str(port),
            "-k",
            str(data),
            "-c",
            "listen_addresses=127.0.0.1",
            "-c",
            "max_connections=200",
            "-c",
            f"fsync={'on' if fsync else 'off'}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres"
    try:
        import psycopg

        deadline = time.monotonic() + 30
        while True:
            try:
                psycopg.connect(
                    f"host=127.0.0.1 port={port} user=postgres dbname=postgres"
                ).close()
                break
            except psycopg.OperationalError:
                if time.monotonic() > deadline or server.poll() is not None:
                    raise
                time.sleep(0.1)
        yield url
    finally:
        pg_ctl = _pg_bin("pg_ctl")
        if pg_ctl is not None:  # the data is thrown away: no shutdown checkpoint
            subprocess.run(
                [*run_as, pg_ctl, "stop", "-m", "immediate", "-D", str(data / "db")],
                capture_output=True,
                check=False,
            )
        server.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            server.wait(10)
        shutil.rmtree(data, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """A PostgreSQL server's URL (maintenance database), for the whole session."""
    given = os.environ.get("SKYLANES_TEST_POSTGRES_URL")
    if given:
        yield given
        return
    if _pg_bin("initdb") is None or _pg_bin("postgres") is None:
        reason = "PostgreSQL binaries (initdb, postgres) not found"
        if os.environ.get("SKYLANES_REQUIRE_POSTGRES") == "1":
            pytest.fail(reason + "; `make test` installs them (scripts/ensure-test-deps)")
        pytest.skip(reason)
    with throwaway_postgres() as url:
        yield url


def new_postgres_database(server_url: str) -> str:
    """A fresh empty database on the server; returns its URL."""
    import psycopg
    from sqlalchemy.engine import make_url

    u = make_url(server_url)
    name = f"skylanes_{uuid.uuid4().hex[:12]}"
    conninfo = f"host={u.host} port={u.port} user={u.username} dbname={u.database}"
    if u.password:
        conninfo += f" password={u.password}"
    with psycopg.connect(conninfo, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return u.set(database=name).render_as_string(hide_password=False)


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A fresh database of each backend."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'uss.db'}"
    server: str = request.getfixturevalue("postgres_url")
    return new_postgres_database(server)


@pytest.fixture(scope="session")
def grid_unit() -> Any:
    """A 4 x 4 grid of 40 m blocks, d = 10 m."""
    return build_unit_graph(load_map("grid:4x4:40"), d=10.0)


@dataclass
class Harness:
    """A running app with an admin and two operators."""

    client: TestClient
    clock: FakeClock
    keys: dict[str, str]
    db_url: str
    unit: Any
    settings: ServiceSettings
    extra: dict[str, Any] = field(default_factory=dict)

    def as_(self, who: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[who]}"}

    def post(self, who: str, path: str, body: dict[str, Any]) -> Any:
        return self.client.post(path, json=body, headers=self.as_(who))

    def get(self, who: str, path: str, **params: Any) -> Any:
        return self.client.get(path, params=params, headers=self.as_(who))


def add_operators(url: str, names: dict[str, str]) -> dict[str, str]:
    engine = make_engine(url)
    keys = {}
    try:
        with make_sessionmaker(engine)() as s:
            for name, role in names.items():
                _, keys[name] = crud.create_operator(s, name=name, role=role)
    finally:
        engine.dispose()
    return keys


def start_uss(url: str, unit: Any, clock: FakeClock, **overrides: Any) -> TestClient:
    settings = ServiceSettings(map="grid:4x4:40", db_url=url, **overrides)
    return TestClient(create_app(settings, unit=unit, clock=clock))


@pytest.fixture
def uss(db_url: str, grid_unit: Any) -> Iterator[Harness]:
    keys = add_operators(db_url, {"admin": "admin", "alice": "operator", "bob": "operator"})
    clock = FakeClock()
    settings = ServiceSettings(map="grid:4x4:40", db_url=db_url)
    with TestClient(create_app(settings, unit=grid_unit, clock=clock)) as client:
        yield Harness(client, clock, keys, db_url, grid_unit, settings)
