"""Many servers on one PostgreSQL database: each airspace a replica of one ordered log.

With PostgreSQL any number of ``skylanes serve`` processes may share a database. The
database is the one point of truth and of ordering; each server plans on its own
in-memory airspace, a replica of what is stored, kept in step by the table
``skylanes_changes`` (:class:`~skylanes.service.db.ChangeRow`):

- Every transaction that changes the airspace (new operations, an ending, replans and
  reroutes, zones posted or lifted) first takes one transaction-scoped advisory lock
  (``pg_advisory_xact_lock``) and writes one row of the log. So the log's order is the
  order of commit, and a reader that sees a change sees every change before it.
- Under that lock, before writing, the server reads the changes the others committed
  since the last one it applied. New trajectories (new operations, replans) are
  checked against those changes' operations and zones on a scratch airspace: one that
  no longer fits is refused (its request answered 409, naming the conflict), the
  others are written. A zone is posted only on an airspace that is up to date.
- Each change is announced (``NOTIFY``); a listening thread then applies the others'
  changes to the airspace, holding it alone: new operations are allocated, ended ones
  released. An allocation decided here but not yet committed that a change of another
  server meets is dropped and its request refused when it commits. Anything else (a
  replan, a zone, an operation that cannot be allocated as stored) rebuilds the
  airspace from storage, the stored rows being the truth.

A server that dies between its commit and its own airspace loses nothing: the
committed rows and their log entry are there for the others, and it rebuilds from
storage when restarted. SQLite keeps one server per database
(:mod:`~skylanes.service._writer`).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import uuid
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from sqlalchemy import Table, func, insert, select, text

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.errors import (
    ReplicaDoubtError,
    SkylanesError,
    StaleAirspaceError,
    UnknownOperationError,
)
from skylanes.plans import Conflict
from skylanes.service import crud
from skylanes.service._startup import before_rejoins, rebuild
from skylanes.service.db import ChangeRow, OperationRow, ZoneRow
from skylanes.trajectory import Trajectory
from skylanes.zones import blocked_resources, parse_zones

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Sequence

    from sqlalchemy.engine import Engine
    from sqlalchemy.orm import Session, sessionmaker

    from skylanes.graph.unit import UnitGraph
    from skylanes.service._commit import GroupCommit
    from skylanes.service._overlay import Overlay
    from skylanes.service._zones import ZoneBook
    from skylanes.service.settings import ServiceSettings

__all__ = ["CHANNEL", "Changes", "Replica", "blocked_claims"]

logger = logging.getLogger(__name__)

LOG_KEY = 0x5C_71_A9_E6
"""The transaction-scoped advisory lock every writer of the log takes first."""
MONITOR_KEY = 0x5C_71_A9_E7
"""The session advisory lock of the one server that runs the in-flight monitor."""
CHANNEL = "skylanes_changes"
"""The ``NOTIFY`` channel of the log (the payload is the writing server's id)."""
INCREMENTAL = ("op", "end")
"""Kinds of change applied to the airspace in place; the others rebuild it."""

_LOG: Table = ChangeRow.__table__  # type: ignore[assignment]


class _Uss(Protocol):
    """What the replica needs of :class:`skylanes.service.core.Uss`."""

    settings: ServiceSettings
    unit: UnitGraph
    engine: Engine
    sessions: sessionmaker[Any]
    _overlay: Overlay
    _commit: GroupCommit
    _pending: dict[str, int]
    zones: ZoneBook

    @property
    def airspace(self) -> CompiledAirspace: ...

    def now_step(self) -> int: ...


def blocked_claims(
    air: CompiledAirspace,
    held: Sequence[tuple[str, Trajectory]],
    claims: Sequence[tuple[str, Trajectory]],
) -> list[tuple[str, Trajectory]]:
    """The ``claims`` that use a resource the ``held`` trajectories block, at some step.

    What :meth:`~skylanes.airspace.Airspace.first_conflict` finds on an airspace holding
    ``held`` alone, without its zones, in a few array operations: a held resource at a
    step blocks every resource of its conflict set at that step (``air`` only gives the
    steps' resources under its hover policy).

    Examples
    --------
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> unit = build_unit_graph(load_map("grid:1x2:20"), d=10)
    >>> air = CompiledAirspace(unit)
    >>> a, later = Trajectory(5, [0, 2]), Trajectory(9, [0, 2])
    >>> [op for op, _ in blocked_claims(air, [("a", a)], [("b", a), ("c", later)])]
    ['b']
    """
    if not held or not claims:
        return []
    unit = air.unit
    conf_ptr, conf_idx = unit.conflict_ptr, unit.conflict_idx
    pairs = [air.step_resources(tr) for _, tr in held]
    times = np.concatenate([t for t, _ in pairs])
    res = np.concatenate([r for _, r in pairs])
    counts = conf_ptr[res + 1] - conf_ptr[res]
    total = int(counts.sum())
    first = np.repeat(np.cumsum(counts) - counts, counts)
    blocked = conf_idx[np.repeat(conf_ptr[res], counts) + np.arange(total) - first]
    n = np.int64(unit.n_resources)
    keys = np.unique(np.repeat(times, counts).astype(np.int64) * n + blocked)
    if not keys.size:
        return []
    out = []
    for op, tr in claims:  # (keys is sorted: a binary search per step, not a sort per claim)
        t, r = air.step_resources(tr)
        wanted = t.astype(np.int64) * n + r
        at = np.minimum(np.searchsorted(keys, wanted), keys.shape[0] - 1)
        if (keys[at] == wanted).any():
            out.append((op, tr))
    return out


@dataclass(frozen=True)
class Changes:
    """What :meth:`Replica.read` found in the log.

    Every row since the last one applied, the other servers' among them, and their
    operations as stored (when all are new operations or endings).
    """

    rows: Sequence[Any]
    foreign: Sequence[Any]
    stored: dict[str, OperationRow]

    @property
    def need_airspace(self) -> bool:
        """Whether applying them changes the airspace (changes of another server)."""
        return bool(self.foreign)


def _live(row: Any, now: int) -> bool:  # noqa: ANN401
    return row.state in crud.ACTIVE_STATES and row.t_end > now


class Replica:
    """The shared log as one server sees it: what it applied, what it writes, who leads.

    Parameters
    ----------
    uss
        The server (its airspace, overlay, zones, storage and decided allocations).
    """

    def __init__(self, uss: _Uss) -> None:
        self._uss = uss
        self.instance = uuid.uuid4().hex
        """This server's id in the log (new at every start)."""
        self.applied = 0
        """Every change of another server up to this position of the log is applied."""
        self.behind = 0
        """Changes of other servers committed and not yet applied, at the last look."""
        self._synced = time.monotonic()  # when the airspace was last known up to date
        self._sync = threading.Lock()  # (applied, doomed and the replica's changes)
        self._catching = threading.Lock()  # (one read and application of the log at a time)
        self._doomed: dict[str, Conflict] = {}  # decided here, met by another's change
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._listened = False  # (whether the listening thread was ever started)
        self._leader: Any = None  # the connection holding MONITOR_KEY, if this one leads
        self.rebuilds = 0
        """How many times the airspace was rebuilt from storage to take a change."""

    # -- start-up --------------------------------------------------------------------------
    def position(self) -> int:
        """The log's newest position (read before the airspace is rebuilt at start-up).

        Changes committed between this read and the rebuild's are applied again, which
        changes nothing: applying is idempotent.
        """
        with self._uss.sessions() as s:
            head = s.execute(select(func.max(_LOG.c.seq))).scalar()
        self.applied = int(head or 0)
        self._synced = time.monotonic()
        return self.applied

    # -- lag -------------------------------------------------------------------------------
    def lag_seconds(self) -> float:
        """Seconds since the airspace was last known to hold every committed change.

        0 until the listening thread is started (a server without it is caught up by
        its own writes, each checked against the log all the same).
        """
        if not self._listened:
            return 0.0
        if not self.behind and time.monotonic() - self._synced <= self._uss.settings.sync_poll_s:
            return 0.0
        return max(0.0, time.monotonic() - self._synced)

    # -- writers ---------------------------------------------------------------------------
    def guard(
        self,
        session: Session,
        claims: Sequence[tuple[str, Trajectory]] = (),
        *,
        strict: bool = False,
    ) -> dict[str, Conflict]:
        """Take the log's lock in ``session``'s transaction; the claims that no longer fit.

        ``claims`` are the new trajectories about to be written, decided on this
        airspace. Each is checked against the changes other servers committed since the
        last one applied here, and against the allocations this server dropped for such
        changes; those that meet one are returned with the conflict, to be refused.
        With ``strict``, any such change raises instead (a zone is posted only on an
        airspace that is up to date).

        Raises
        ------
        StaleAirspaceError
            ``strict``, and another server changed the airspace meanwhile.
        """
        session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": LOG_KEY})
        with self._sync:
            lost = {op: self._doomed[op] for op, _ in claims if op in self._doomed}
            rows = session.execute(
                select(_LOG.c.seq, _LOG.c.instance, _LOG.c.kind, _LOG.c.ids)
                .where(_LOG.c.seq > self.applied)
                .order_by(_LOG.c.seq)
            ).all()
            foreign = [r for r in rows if r.instance != self.instance]
            if not foreign:
                if rows:  # (only this server's own changes since: applied already)
                    self.applied = int(rows[-1].seq)
                return lost
            if strict:
                msg = "another server changed the airspace meanwhile; try again"
                raise StaleAirspaceError(msg)
            pending = [(op, tr) for op, tr in claims if op not in lost]
            if pending:
                lost.update(self._meets(session, foreign, pending))
        return lost

    def _meets(
        self, session: Session, changes: Sequence[Any], claims: Sequence[tuple[str, Trajectory]]
    ) -> dict[str, Conflict]:
        """The claims that meet what ``changes`` (of other servers) hold, with the conflict."""
        # (every kind but a zone's names operations: new, replanned, preempted or ended)
        ops = sorted({i for c in changes if c.kind != "zone" for i in c.ids})
        zones = sorted({i for c in changes if c.kind == "zone" for i in c.ids})
        routes = []
        if ops:
            q = select(OperationRow).where(OperationRow.id.in_(ops)).order_by(OperationRow.seq)
            routes = [r for r in session.scalars(q) if r.state in crud.ACTIVE_STATES]
        held = [(r.id, Trajectory(r.t0, r.vertices, r.ground)) for r in routes]
        if routes:  # (and what those that rejoined their plan keep of their versions before)
            now = self._uss.airspace.now
            ids = [r.id for r in routes]
            held += before_rejoins(
                crud.rejoined_versions(session, now=now, operation_ids=ids), now
            )
        suspects = list(claims)
        if not zones:  # (the common case, screened at once: only those it flags are named)
            suspects = blocked_claims(self._uss.airspace, held, claims)
        if not suspects:
            return {}
        start = min([tr.t0 for _, tr in suspects] + [tr.t0 for _, tr in held])
        scratch = Airspace(self._uss.unit, hover=self._uss.settings.hover, now=start)
        for op, tr in held:  # (committed together: they never conflict)
            scratch.allocate(op, tr)
        if zones:
            for z in session.scalars(select(ZoneRow).where(ZoneRow.id.in_(zones))):
                for zone in parse_zones(z.feature):
                    scratch.add_zone(
                        blocked_resources(self._uss.unit, zone), start=zone.start, end=zone.end
                    )
        lost = {}
        for op, tr in suspects:
            conflict = scratch.first_conflict(tr)
            if conflict is not None:
                lost[op] = conflict
        if lost:
            logger.info("%d approvals met changes of another server: refused", len(lost))
        return lost

    def wait_for_writers(self, session: Session) -> None:
        """Take the log's lock in ``session``'s transaction: every writer before has ended."""
        session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": LOG_KEY})

    def record(self, session: Session, kind: str, ids: Iterable[str]) -> None:
        """Write one change to the log and announce it (in ``session``'s transaction).

        :meth:`guard` must have taken the log's lock in this transaction before.
        """
        session.execute(insert(_LOG).values(instance=self.instance, kind=kind, ids=list(ids)))
        session.execute(text("SELECT pg_notify(:c, :p)"), {"c": CHANNEL, "p": self.instance})

    # -- applying the others' changes ------------------------------------------------------
    @contextlib.contextmanager
    def catching_up(self) -> Iterator[None]:
        """Hold this around :meth:`read` and the :meth:`catch_up` of what it read.

        One catch-up at a time, so that what one read is never applied after a later
        read was (an ending applied, then the operation allocated again from the older
        read).
        """
        with self._catching:
            yield

    def read(self) -> Changes | None:
        """The changes committed since the last one applied here, read from storage.

        Made before the airspace is taken alone (hold :meth:`catching_up`), so that the
        searches wait only for the changes' application, not for the database's answer.
        ``None`` if storage could not be read (logged: what is not applied yet is still
        checked by every commit, :meth:`guard`).
        """
        uss = self._uss
        try:
            with uss.sessions() as s:
                s.connection(execution_options={"isolation_level": "REPEATABLE READ"})
                rows = s.execute(
                    select(_LOG.c.seq, _LOG.c.instance, _LOG.c.kind, _LOG.c.ids)
                    .where(_LOG.c.seq > self.applied)
                    .order_by(_LOG.c.seq)
                ).all()
                foreign = [r for r in rows if r.instance != self.instance]
                ids = sorted({i for r in foreign for i in r.ids})
                stored = {}
                if foreign and all(r.kind in INCREMENTAL for r in foreign):
                    q = select(OperationRow).where(OperationRow.id.in_(ids))
                    stored = {r.id: r for r in s.scalars(q)}
        except Exception:
            logger.exception("the log could not be read yet (every commit still checks it)")
            return None
        return Changes(rows, foreign, stored)

    def catch_up(self, changes: Changes | None = None) -> None:
        """Apply the changes other servers committed since the last one applied here.

        ``changes``: what :meth:`read` gave (read now if not given); only changes of
        other servers need the airspace alone (everything decided applied), the others
        are taken without it (:meth:`Changes.need_airspace`). New operations are
        allocated and ended ones released in place; any other change, or a doubt,
        rebuilds the airspace from storage. A failure is logged, not raised: what is not
        applied yet is still checked by every commit (:meth:`guard`).
        """
        if changes is None:
            changes = self.read()
        if changes is None:
            return
        try:
            self._catch_up(changes)
        except Exception:
            logger.exception("the log could not be applied yet (every commit still checks it)")

    def _catch_up(self, changes: Changes) -> None:
        rows, foreign, stored = changes.rows, changes.foreign, changes.stored
        if not rows:
            self._up_to_date()
            return
        if any(r.kind not in INCREMENTAL for r in foreign):
            self._rebuild()
            return
        with self._sync:
            try:
                for r in foreign:
                    for op in r.ids:
                        self._apply(r.kind, stored.get(op))
            except (ReplicaDoubtError, SkylanesError, ValueError) as exc:
                logger.warning("a change of another server rebuilds the airspace: %s", exc)
                doubt = True
            else:
                doubt = False
                self.applied = max(self.applied, int(rows[-1].seq))
        if doubt:
            self._rebuild()
            return
        self._up_to_date()

    def _up_to_date(self) -> None:
        self.behind = 0
        self._synced = time.monotonic()

    def _apply(self, kind: str, row: OperationRow | None) -> None:
        """Apply one operation's change as stored now (idempotent)."""
        air = self._uss.airspace
        if row is None:
            return
        held = air.trajectories()
        if kind == "end" or not _live(row, air.now):
            for key in [k for k in held if k == row.id or k.startswith(f"{row.id}@")]:
                with contextlib.suppress(UnknownOperationError):
                    air.release(key, since=row.held_until)
            return
        if row.id in held:
            return  # (applied already: a rebuild read it)
        if row.trajectory_version != 1:
            msg = f"operation {row.id} was replanned"
            raise ReplicaDoubtError(msg)
        trajectory = Trajectory(row.t0, row.vertices, row.ground)
        if trajectory.t0 < air.now:
            msg = f"operation {row.id} departed before this airspace's present"
            raise ReplicaDoubtError(msg)
        while (conflict := air.first_conflict(trajectory)) is not None:
            holder = conflict.holder
            if conflict.zone is not None or holder not in self._uss._pending:
                msg = f"operation {row.id} meets {conflict.describe()}"
                raise ReplicaDoubtError(msg)
            # decided here, not committed: refused when it commits, even if a doubt
            # rebuilds the airspace next (the conflict relation is symmetric: it meets
            # the stored operation where that one meets it)
            self._doomed[holder] = Conflict(
                step=conflict.step,
                resource=conflict.blocking_resource,
                blocking_resource=conflict.resource,
                holder=row.id,
            )
            air.release(holder)
            logger.info("approval %s dropped: another server's %s holds its space", holder, row.id)
        air.allocate(row.id, trajectory)

    def _rebuild(self) -> None:
        """Rebuild the airspace from storage (no commit of this server meanwhile).

        The allocations decided here but not committed yet are put back if they still
        fit, else dropped (refused when they commit); so are those whose commit storage
        could not tell yet (held until it can). One may have taken off already (its
        commit slow): the airspace is rebuilt as of the earliest take-off among them, so
        that each is checked and put back whole, then advanced to the present.
        """
        uss = self._uss
        with uss._commit.locked(), self._sync:
            with uss.sessions() as s:
                head = int(s.execute(select(func.max(_LOG.c.seq))).scalar() or 0)
            old = uss.airspace
            # (held beside storage: decided and not committed yet, or committed and not
            # known to be stored yet, which a commit in flight may still store)
            keep = set(uss._pending) | set(uss._commit.unsettled)
            mine = {op: tr for op, tr in old.trajectories().items() if op in keep}
            present = max(uss.now_step(), old.now)
            since = min([present, *(tr.t0 for tr in mine.values())])
            air = rebuild(uss.sessions, uss.unit, uss.settings, since)
            uss._overlay.airspace = air
            try:
                uss.zones.reload()
            except BaseException:
                uss._overlay.airspace = old
                raise
            for op, tr in mine.items():
                met = air.first_conflict(tr)
                if met is None:
                    air.allocate(op, tr)
                elif op in uss._pending:
                    self._doomed[op] = met
                # (one not known to be stored that meets what is stored was not: the
                # commit it met was ordered after its own, and would have met it)
            air.advance(present)
            self.applied = max(self.applied, head)
            self.rebuilds += 1
        air.bitmap()
        self._up_to_date()
        logger.info("airspace rebuilt from storage at change %d", head)

    def forget(self, op: str) -> None:
        """Forget a dropped allocation once its request is answered."""
        with self._sync:
            self._doomed.pop(op, None)

    # -- the listening thread --------------------------------------------------------------
    def start(self, apply: Any) -> None:  # noqa: ANN401
        """Listen for the others' changes; ``apply()`` applies them (holding the airspace).

        ``apply`` is called on each announcement of another server and every
        ``sync_poll_s`` seconds when the log holds changes not applied yet.
        """
        if self._thread is not None:
            return
        self._listened = True
        self._synced = time.monotonic()

        def run() -> None:
            while not self._stop.is_set():
                try:
                    self._listen(apply)
                except Exception:
                    logger.exception("listening to the log failed; listening again")
                    self._stop.wait(self._uss.settings.sync_poll_s)

        self._thread = threading.Thread(target=run, name="skylanes-replica", daemon=True)
        self._thread.start()

    def _listen(self, apply: Any) -> None:  # noqa: ANN401
        raw = self._uss.engine.raw_connection()
        try:
            conn: Any = raw.driver_connection
            conn.autocommit = True
            conn.execute(f"LISTEN {CHANNEL}")
            poll = self._uss.settings.sync_poll_s
            looked = time.monotonic()
            while not self._stop.is_set():
                # the first announcement (or none within poll), then those already here
                heard = list(conn.notifies(timeout=poll, stop_after=1))
                heard += list(conn.notifies(timeout=0.0))
                if self._stop.is_set():
                    return
                if any(n.payload != self.instance for n in heard):
                    apply()  # (another server's change: applied at once)
                    looked = time.monotonic()
                    continue
                if heard and time.monotonic() - looked < poll:
                    continue  # (only this server's own: nothing to apply)
                looked = time.monotonic()
                behind = conn.execute(
                    "SELECT count(*) FROM skylanes_changes WHERE seq > %s AND instance <> %s",
                    (self.applied, self.instance),
                ).fetchone()
                self.behind = int(behind[0]) if behind else 0
                if self.behind:
                    apply()
                else:
                    self._up_to_date()
        finally:
            with contextlib.suppress(Exception):
                raw.invalidate()

    def stop(self) -> None:
        """Stop listening; give up leading the monitor."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None
        if self._leader is not None:
            with contextlib.suppress(Exception):
                self._leader.close()
            self._leader = None

    # -- the monitor's leader --------------------------------------------------------------
    def leads_monitor(self) -> bool:
        """Whether this server runs the in-flight monitor (one server at a time does).

        The first to take a session advisory lock leads until its connection dies (its
        process with it); the others try again at each of their ticks.
        """
        try:
            if self._leader is not None:
                self._leader.execute(text("SELECT 1"))
                return True
            conn = self._uss.engine.connect()
            got = conn.execute(text("SELECT pg_try_advisory_lock(:k)"), {"k": MONITOR_KEY})
            if got.scalar():
                conn.commit()
                self._leader = conn
                logger.info("this server runs the in-flight monitor")
                return True
            conn.close()
        except Exception:
            logger.exception("cannot tell whether this server leads the monitor")
            if self._leader is not None:
                with contextlib.suppress(Exception):
                    self._leader.invalidate()
                self._leader = None
        return False
