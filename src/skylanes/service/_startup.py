"""Start-up: the database's fingerprint, the airspace rebuilt from storage, the warm-up.

A database remembers the map, the hover policy and the step length it was made with
(its *fingerprint*) and the epoch of its steps; a server started with other ones refuses
it. The airspace is then rebuilt from storage: every accepted or activated operation
that has not landed is allocated again, in approval order, and the airspace advances to
the present step. Before that, each compiled kernel is called once on a scratch
airspace, so that loading it does not fall on the first requests.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy.exc import IntegrityError

from skylanes._blas import skip_blas_probe
from skylanes.airspace import CompiledAirspace
from skylanes.errors import ServiceStateError, SkylanesError
from skylanes.planners.fast import fast_plan
from skylanes.planners.warmup import exercise_airspace, search_aside, warm_up_request
from skylanes.plans import Plan
from skylanes.service import crud
from skylanes.service._inflight import history_of
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from collections.abc import Callable

    from sqlalchemy.orm import sessionmaker

    from skylanes.graph.unit import UnitGraph
    from skylanes.service.settings import ServiceSettings

__all__ = ["before_rejoins", "check_meta", "fingerprint", "rebuild", "warm_up"]

logger = logging.getLogger(__name__)


def fingerprint(unit: UnitGraph, settings: ServiceSettings) -> dict[str, str]:
    """What a database must have been made with to be served with ``unit`` and ``settings``."""
    digest = hashlib.sha256()
    for arr in (unit.xyz, unit.edge_src, unit.edge_dst, np.array([unit.d])):
        digest.update(np.ascontiguousarray(arr).tobytes())
    return {
        "graph": (
            f"{unit.n_vertices} vertices, {unit.n_edges} unit edges, d = {unit.d:g} m, "
            f"sha256 {digest.hexdigest()[:16]}"
        ),
        "hover": settings.hover,
        "step_seconds": repr(settings.step_seconds),
    }


def check_meta(
    sessions: sessionmaker[Any],
    unit: UnitGraph,
    settings: ServiceSettings,
    clock: Callable[[], dt.datetime],
) -> dt.datetime:
    """The database's epoch; a new database gets one (the present minute) and its fingerprint.

    Raises
    ------
    ServiceStateError
        The database was made with another map, hover policy or step length.
    """
    with sessions() as s:
        epoch_text = crud.get_meta(s, key="epoch")
        wanted = fingerprint(unit, settings)
        if epoch_text is None:
            now = clock().astimezone(dt.UTC).replace(second=0, microsecond=0)
            try:
                crud.set_meta(s, key="epoch", value=now.isoformat())
                for k, v in wanted.items():
                    crud.set_meta(s, key=k, value=v)
                s.commit()
            except IntegrityError:  # another server made it at the same moment: its stands
                s.rollback()
                epoch_text = crud.get_meta(s, key="epoch")
                if epoch_text is None:
                    raise
            else:
                logger.info("new USS database, epoch %s", now.isoformat())
                return now
        for k, v in wanted.items():
            stored = crud.get_meta(s, key=k)
            if stored is not None and stored != v:
                msg = (
                    f"this database was created with {k} = {stored!r}, "
                    f"not {v!r}; serve it with the same map and options or use another --db"
                )
                raise ServiceStateError(msg)
        return dt.datetime.fromisoformat(epoch_text)


def rebuild(
    sessions: sessionmaker[Any], unit: UnitGraph, settings: ServiceSettings, now: int
) -> CompiledAirspace:
    """The airspace of the operations stored live at step ``now``, advanced to ``now``.

    Raises
    ------
    ServiceStateError
        A stored operation cannot be allocated again (storage is inconsistent).
    """
    skip_blas_probe()  # (before the first compiled call of the server: numba's set-up)
    with sessions() as s:
        rows = crud.live_routes(s, now=now)
        rejoined = crud.rejoined_versions(s, now=now)
    held = _trajectories(rows) + before_rejoins(rejoined, now)
    start = min([now, *(tr.t0 for _, tr in held)])
    air = CompiledAirspace(unit, hover=settings.hover, now=start)
    try:
        air.allocate_all(held)  # (all at once: the same as one by one)
    except (SkylanesError, ValueError, TypeError):
        _name_the_inconsistent(unit, settings, start, rows)
        raise
    air.advance(max(now, start))
    logger.info("airspace rebuilt from storage: %d operations held", len(rows))
    return air


def before_rejoins(rejoined: dict[str, list[Any]], now: int) -> list[tuple[str, Trajectory]]:
    """The steps operations that rejoined the graph hold of their versions before.

    A drone off its plan that rejoins the graph at ``since`` keeps the steps of its
    previous version before ``since`` (:class:`skylanes.versions.History`): each such
    stretch, still to come at ``now``, is held as ``"<id>@<n>"``.
    """
    out = []
    for op, versions in rejoined.items():
        history = history_of(op, versions)
        out += [
            (key, tr)
            for key, tr in history.flown_trajectories().items()
            if key != op and tr.t_end > now
        ]
    return out


def _trajectories(rows: list[tuple[str, int, int, str, str]]) -> list[tuple[str, Trajectory]]:
    """The trajectories of :func:`crud.live_routes`' rows.

    The lists' JSON texts are read as two runs of numbers (numpy's text parser), each
    row's share known from its steps; rows the parser would not read so (not a plain
    list of integers, or a list whose length disagrees with the row's steps) are decoded
    one by one, each trajectory the lists as stored.
    """
    steps = [t_end - t0 for _, t0, t_end, _, _ in rows]
    try:
        verts = _numbers([v for _, _, _, v, _ in rows], [n + 1 for n in steps])
        ground = _numbers([g for _, _, _, _, g in rows], steps)
    except ValueError:
        return [(op, Trajectory(t0, json.loads(v), json.loads(g))) for op, t0, _, v, g in rows]
    out = []
    vi = gi = 0
    for op, t0, t_end, _, _ in rows:
        n = t_end - t0
        out.append((op, Trajectory(t0, verts[vi : vi + n + 1], ground[gi : gi + n])))
        vi += n + 1
        gi += n
    return out


def _numbers(texts: list[str], lengths: list[int]) -> np.ndarray:
    """The integers of the JSON lists ``texts``, in one array: ``lengths[i]`` in ``texts[i]``.

    Raises ``ValueError`` unless they are plain lists of integers of those lengths.
    """
    pieces = []
    for text, length in zip(texts, lengths, strict=True):
        inner = text.strip()
        if not (inner.startswith("[") and inner.endswith("]")):
            raise ValueError(text[:40])
        inner = inner[1:-1].strip()
        if (inner.count(",") + 1 if inner else 0) != length:  # (cut by the row's steps)
            msg = f"a list of {length} numbers expected: {text[:40]}"
            raise ValueError(msg)
        if inner:
            pieces.append(inner)
    expected = sum(lengths)
    if not pieces:
        if expected:
            msg = "missing numbers"
            raise ValueError(msg)
        return np.zeros(0, dtype=np.int64)
    with warnings.catch_warnings():  # (numpy warns of text it cannot read to its end)
        warnings.simplefilter("error")
        try:
            values = np.fromstring(",".join(pieces), dtype=np.int64, sep=",")
        except Warning as exc:
            raise ValueError(str(exc)) from exc
    if values.shape[0] != expected:  # (a float, a nested list or a length that differs)
        msg = f"{values.shape[0]} numbers, {expected} expected"
        raise ValueError(msg)
    return values


def _name_the_inconsistent(
    unit: UnitGraph, settings: ServiceSettings, start: int, rows: list[Any]
) -> None:
    """Allocate ``rows`` one by one; raise naming the first that cannot be."""
    air = CompiledAirspace(unit, hover=settings.hover, now=start)
    for op, t0, _, vertices, ground in rows:
        try:
            air.allocate(op, Trajectory(t0, json.loads(vertices), json.loads(ground)))
        except (SkylanesError, ValueError, TypeError) as exc:
            msg = f"stored operation {op} cannot be allocated again: {exc}"
            raise ServiceStateError(msg) from exc


def warm_up(unit: UnitGraph, settings: ServiceSettings) -> None:
    """Plan, allocate and release one flight on a scratch airspace, before serving.

    The first call of each compiled kernel loads it from numba's cache (tens of
    milliseconds each); made here, it does not fall on the first requests. Nothing of it
    reaches the airspace or storage. On a first run (nothing cached) the search compiles
    in a second process while this one compiles the airspace's kernels
    (:func:`skylanes.planners.warmup.search_aside`).
    """
    skip_blas_probe()
    if unit.n_edges == 0:
        return
    request = warm_up_request(unit)
    scratch = CompiledAirspace(unit, hover=settings.hover, merge=False)
    aside = search_aside(scratch, request, semantics=settings.semantics, clocks=settings.clocks)
    if aside is not None:
        try:  # meanwhile: the airspace's kernels, both ways of allocating
            exercise_airspace(scratch, request)
            exercise_airspace(CompiledAirspace(unit, hover=settings.hover, merge=True), request)
        except BaseException:
            aside.cancel()
            raise
        aside.wait()
    for merge in (False, True):  # both ways of allocating (see BlockStore.merge)
        scratch = CompiledAirspace(unit, hover=settings.hover, merge=merge)
        plan = fast_plan(
            scratch,
            request,
            semantics=settings.semantics,
            clocks=settings.clocks,
            allocate=True,
        )
        if isinstance(plan, Plan):
            scratch.fits(plan.trajectory)
            lists = scratch.lists_of(plan.trajectory)  # (what a decision reads: the overlay)
            scratch.growth_bound(lists, scratch.list_lengths(lists))
            scratch.release(request.operation_id)
    logger.debug("compiled kernels loaded")
