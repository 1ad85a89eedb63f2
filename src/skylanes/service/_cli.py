"""The service's commands: ``skylanes serve`` and ``skylanes operators``."""

from __future__ import annotations

import gc
import json
import sys
from typing import TYPE_CHECKING, Any

from skylanes.errors import ParameterError
from skylanes.service.settings import DEFAULT_DB_URL

if TYPE_CHECKING:
    import argparse

    from skylanes.service.settings import ServiceSettings

__all__ = ["COMMANDS", "add_parsers"]


def add_parsers(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    """Add ``serve`` and ``operators`` to the ``skylanes`` parser."""
    p = sub.add_parser(
        "serve",
        help="run the USS: the HTTP API for operators",
        description="Options left out come from SKYLANES_* environment variables "
        "(SKYLANES_DB_URL, SKYLANES_HOVER, ...), else from the defaults shown.",
    )
    p.add_argument("map", metavar="MAP", help="map or built graph (as for graph-stats)")
    p.add_argument("--d", type=float, default=None, metavar="METRES", help="safety distance (10)")
    p.add_argument(
        "--crop", action="store_true", default=None, help="crop to the bounds in the file"
    )
    p.add_argument("--db", default=None, metavar="URL", help=f"SQLAlchemy URL ({DEFAULT_DB_URL})")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--hover", choices=["free", "reserved"], default=None, help="(reserved)")
    p.add_argument("--semantics", choices=["paper", "skylanes"], default=None, help="(skylanes)")
    p.add_argument("--step-seconds", type=float, default=None, help="length of a time step (1)")
    p.add_argument(
        "--clocks",
        choices=["greedy", "certified", "pareto"],
        default=None,
        help="max_flight clocks: greedy (default), certified or pareto (exact, slower)",
    )
    p.add_argument(
        "--ssl-keyfile", default=None, metavar="PEM", help="serve HTTPS with this private key"
    )
    p.add_argument(
        "--ssl-certfile", default=None, metavar="PEM", help="and this certificate (chain)"
    )
    p.add_argument("--log-level", default="warning", help="uvicorn's log level")

    p = sub.add_parser("operators", help="manage the USS's operators and their API keys")
    osub = p.add_subparsers(dest="operators_command", metavar="ACTION", parser_class=type(p))
    osub.required = True
    q = osub.add_parser("add", help="add an operator; prints its API key once")
    q.add_argument("name")
    q.add_argument(
        "--role",
        choices=["operator", "authority", "admin"],
        default=None,
        help="its role (default operator): an authority also sees all traffic and the "
        "metrics; an admin also manages operators",
    )
    q.add_argument("--admin", action="store_true", help="the same as --role admin")
    q.add_argument("--db", default=None, metavar="URL", help="(SKYLANES_DB_URL, else the default)")
    q.add_argument("--json", action="store_true", help="print {name, role, api_key} as JSON")
    q = osub.add_parser("list", help="list operators")
    q.add_argument("--db", default=None, metavar="URL", help="(SKYLANES_DB_URL, else the default)")
    q = osub.add_parser(
        "rotate-key", help="give an operator a new API key (printed once); the old one stops"
    )
    q.add_argument("name")
    q.add_argument("--db", default=None, metavar="URL", help="(SKYLANES_DB_URL, else the default)")
    q.add_argument("--json", action="store_true", help="print {name, role, api_key} as JSON")
    q = osub.add_parser(
        "priority", help="set the highest priority (0 to 100) an operator's requests may carry"
    )
    q.add_argument("name")
    q.add_argument("max_priority", type=int, choices=range(101), metavar="MAX_PRIORITY")
    q.add_argument("--db", default=None, metavar="URL", help="(SKYLANES_DB_URL, else the default)")
    for action, what in (("disable", "refuse its key"), ("enable", "accept its key again")):
        q = osub.add_parser(action, help=f"{action} an operator: {what} (its operations stay)")
        q.add_argument("name")
        q.add_argument(
            "--db", default=None, metavar="URL", help="(SKYLANES_DB_URL, else the default)"
        )


def _cmd_serve(args: argparse.Namespace) -> int:
    # no collection passes while the server starts: importing and rebuilding make many
    # objects that all live on (the app's start collects once, then freezes them)
    gc.disable()
    try:
        return _serve(args)
    finally:
        gc.enable()


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from skylanes.service import create_app

    if not 0 < args.port < 65536:
        msg = f"--port must be in 1..65535, got {args.port}"
        raise ParameterError(msg)
    given = {
        "map": args.map,
        "d": args.d,
        "crop": args.crop,
        "db_url": args.db,
        "hover": args.hover,
        "semantics": args.semantics,
        "step_seconds": args.step_seconds,
        "clocks": args.clocks,
    }
    settings = _settings({k: v for k, v in given.items() if v is not None})
    keyfile, certfile = _tls_files(args.ssl_keyfile, args.ssl_certfile)
    from skylanes.planners.warmup import compiling_message, kernels_cached

    if not kernels_cached():
        print(compiling_message(), file=sys.stderr, flush=True)
    app = create_app(settings)
    from sqlalchemy.engine import make_url

    from skylanes.service._http import header_timeout_protocol

    shown = make_url(settings.db_url).render_as_string(hide_password=True)
    scheme = "https" if certfile else "http"
    print(
        f"skylanes USS on {scheme}://{args.host}:{args.port} (docs at /docs), database {shown}",
        file=sys.stderr,
        flush=True,
    )
    gc.enable()
    uvicorn.run(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        access_log=False,
        http=header_timeout_protocol(settings.header_timeout_seconds),
        timeout_keep_alive=settings.keep_alive_seconds,
        limit_concurrency=settings.max_connections,
        h11_max_incomplete_event_size=16 * 1024,  # (headers, should h11 be used)
        ssl_keyfile=keyfile,
        ssl_certfile=certfile,
    )
    return 0


def _tls_files(keyfile: str | None, certfile: str | None) -> tuple[str | None, str | None]:
    """Uvicorn's TLS options, both or neither, each a readable file."""
    from pathlib import Path

    if (keyfile is None) != (certfile is None):
        msg = "--ssl-keyfile and --ssl-certfile go together"
        raise ParameterError(msg)
    if keyfile is None or certfile is None:
        return None, None
    for option, path in (("--ssl-keyfile", keyfile), ("--ssl-certfile", certfile)):
        if not Path(path).is_file():
            msg = f"{option} {path}: no such file"
            raise ParameterError(msg)
    return keyfile, certfile


def _settings(given: dict[str, Any]) -> ServiceSettings:
    """Settings from the options given, the environment and the defaults, in that order."""
    from skylanes.service import ServiceSettings

    try:
        return ServiceSettings(**given)
    except ValueError as exc:  # pydantic's ValidationError
        first = str(exc).splitlines()
        msg = " ".join(first[1:3]) if len(first) > 2 else str(exc)
        raise ParameterError(msg) from exc


def _role(role: str | None, *, admin: bool) -> str:
    """The role of ``operators add``: ``--role``, ``--admin`` (admin) or ``operator``."""
    if admin and role not in (None, "admin"):
        msg = f"--admin and --role {role} contradict each other: give one"
        raise ParameterError(msg)
    return "admin" if admin else role or "operator"


def _cmd_operators(args: argparse.Namespace) -> int:
    from skylanes.service import crud
    from skylanes.service.db import make_engine, make_sessionmaker

    engine = make_engine(args.db or _settings({}).db_url)
    try:
        with make_sessionmaker(engine)() as s:
            if args.operators_command == "add":
                role = _role(args.role, admin=args.admin)
                row, key = crud.create_operator(s, name=args.name, role=role)
                if args.json:
                    print(
                        json.dumps({"id": row.id, "name": row.name, "role": role, "api_key": key})
                    )
                else:
                    print(f"operator {row.name!r} (id {row.id}, {role}); its API key, shown once:")
                    print(key)
            elif args.operators_command == "rotate-key":
                row, key = crud.rotate_operator_key(s, name=args.name)
                if args.json:
                    shown = {"id": row.id, "name": row.name, "role": row.role, "api_key": key}
                    print(json.dumps(shown))
                else:
                    print(f"operator {row.name!r} (id {row.id}): its new API key, shown once:")
                    print(key)
            elif args.operators_command == "priority":
                found = crud.set_operator_max_priority_by_name(
                    s, name=args.name, max_priority=args.max_priority
                )
                print(f"operator {found.name!r} (id {found.id}): max priority {args.max_priority}")
            elif args.operators_command in ("disable", "enable"):
                disabled = args.operators_command == "disable"
                row = crud.set_operator_disabled_by_name(s, name=args.name, disabled=disabled)
                print(f"operator {row.name!r} (id {row.id}) {args.operators_command}d")
            else:
                for r in crud.list_operators(s):
                    state = "disabled" if r.disabled else "active"
                    # (a name stored before the rule held is shown escaped)
                    name = r.name if r.name.isprintable() and r.name.isascii() else ascii(r.name)
                    print(f"{r.id:>5}  {name:<24} {r.role:<9} {state}")
    finally:
        engine.dispose()
    return 0


COMMANDS = {"serve": _cmd_serve, "operators": _cmd_operators}
