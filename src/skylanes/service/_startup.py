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
import logging
from typing import TYPE_CHECKING, Any

import numpy as np

from skylanes.airspace import CompiledAirspace
from skylanes.errors import ServiceStateError, SkylanesError
from skylanes.planners.fast import fast_plan
from skylanes.plans import Plan
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.service import crud
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from collections.abc import Callable

    from sqlalchemy.orm import sessionmaker

    from skylanes.graph.unit import UnitGraph
    from skylanes.service.settings import ServiceSettings

__all__ = ["check_meta", "fingerprint", "rebuild", "warm_up"]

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
            crud.set_meta(s, key="epoch", value=now.isoformat())
            for k, v in wanted.items():
                crud.set_meta(s, key=k, value=v)
            s.commit()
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
    with sessions() as s:
        rows = crud.live_operations(s, now=now)
    start = min([now, *(r.t0 for r in rows)])
    air = CompiledAirspace(unit, hover=settings.hover, now=start)
    for r in rows:
        try:
            air.allocate(r.id, Trajectory(r.t0, r.vertices, r.ground))
        except SkylanesError as exc:
            msg = f"stored operation {r.id} cannot be allocated again: {exc}"
            raise ServiceStateError(msg) from exc
    air.advance(max(now, start))
    # the planners' bitmap, made now: its pages are written before the first request
    # (fresh pages are slow to fault in on a VM, and a large map's bitmap is many MB)
    air.bitmap()
    logger.info("airspace rebuilt from storage: %d operations in flight", len(rows))
    return air


def warm_up(unit: UnitGraph, settings: ServiceSettings) -> None:
    """Plan, allocate and release one flight on a scratch airspace, before serving.

    The first call of each compiled kernel loads it from numba's cache (tens of
    milliseconds each); made here, it does not fall on the first requests. Nothing of it
    reaches the airspace or storage.
    """
    if unit.n_edges == 0:
        return
    a, b = int(unit.edge_src[0]), int(unit.edge_dst[0])
    request = GroupRequest(((a,), (b,)), 1, (MaxFlight(0, 1, 8),), operation_id="warm-up")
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
            scratch.release(request.operation_id)
    logger.debug("compiled kernels loaded")
