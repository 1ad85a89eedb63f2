"""The numbered versions of an operation's plan, and what each replan made of it.

An approved operation starts at version 0. Every in-flight replan that changes it
(:func:`skylanes.planners.replan.replan`) adds the next version with its outcome:
``rerouted``, ``diverted``, ``holding``, ``landed`` or ``cancelled``. A version keeps
the whole trajectory the airspace then held, so old and new plans can both be shown, and
:meth:`History.flown` says which part of each version was (or will be) flown: version
``k`` from its ``since`` up to the ``since`` of version ``k + 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Literal, cast

from skylanes.errors import InvalidRequestError
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from skylanes.planners.replan import Replanned
    from skylanes.plans import Visit

__all__ = ["History", "Version", "VersionOutcome"]

VersionOutcome = Literal["approved", "rerouted", "diverted", "holding", "landed", "cancelled"]
"""How a version came about: the approval, or the outcome of the replan that made it."""


@dataclass(frozen=True)
class Version:
    """One numbered version of an operation's plan.

    Attributes
    ----------
    number
        ``0`` for the approved plan, then one more for each change.
    outcome
        ``"approved"`` or the replan's outcome.
    trajectory
        The whole trajectory of this version (from the original take-off, unless the
        drone rejoined the graph off its plan: then from ``since``).
    visits
        Its group visits (only the groups left so far for a holding, diverted or landed
        operation).
    since
        The first step this version decides (the take-off for version 0).
    landing
        The landing site of a diverted or landed version.
    reason
        Why the remaining groups could not be reached, if they could not.
    rejoined
        Whether the drone was off its plan and rejoins the graph at ``since``.
    """

    number: int
    outcome: VersionOutcome
    trajectory: Trajectory
    visits: tuple[Visit, ...]
    since: int
    landing: int | None = None
    reason: str | None = None
    rejoined: bool = False


@dataclass(frozen=True)
class History:
    """Every version of one operation's plan, oldest first.

    Examples
    --------
    >>> from skylanes.trajectory import Trajectory
    >>> h = History.approved("a", Trajectory(0, [0, 1, 2]), ())
    >>> h.number, h.current.outcome, h.status
    (0, 'approved', 'planned')
    """

    operation_id: str
    versions: tuple[Version, ...]

    @classmethod
    def approved(
        cls, operation_id: str, trajectory: Trajectory, visits: tuple[Visit, ...]
    ) -> History:
        """The history of a freshly approved operation: version 0."""
        return cls(
            operation_id, (Version(0, "approved", trajectory, tuple(visits), trajectory.t0),)
        )

    @property
    def current(self) -> Version:
        """The version in force."""
        return self.versions[-1]

    @property
    def number(self) -> int:
        """The number of the version in force."""
        return self.current.number

    @property
    def status(self) -> str:
        """``"planned"`` (approved or rerouted) or the last outcome otherwise."""
        outcome = self.current.outcome
        return "planned" if outcome in ("approved", "rerouted") else outcome

    def record(self, answer: Replanned) -> History:
        """The history with ``answer``'s version added (itself when nothing changed).

        Raises
        ------
        InvalidRequestError
            ``answer`` was not replanned from the version in force (its version is not
            the next number).
        """
        if not answer.changed:
            return self
        if answer.version != self.number + 1:
            msg = (
                f"operation {self.operation_id!r}: the replan made version {answer.version}, "
                f"but the version in force is {self.number}"
            )
            raise InvalidRequestError(msg)
        version = Version(
            answer.version,
            cast("VersionOutcome", answer.outcome),  # (changed: never "unchanged")
            answer.trajectory,
            answer.visits,
            answer.since,
            answer.landing,
            answer.reason,
            answer.rejoined,
        )
        return replace(self, versions=(*self.versions, version))

    def replan_args(self) -> dict[str, Any]:
        """The keywords of :func:`~skylanes.planners.replan.replan` for the version in force.

        ``visits``, ``version`` and, for a diverted operation, ``diverted_to``.
        """
        cur = self.current
        args: dict[str, Any] = {"visits": cur.visits, "version": cur.number}
        if cur.outcome == "diverted":
            args["diverted_to"] = cur.landing
        return args

    def flown(self) -> list[tuple[int, Trajectory]]:
        """The part of each version flown: ``(number, piece)``, oldest first.

        Version ``k`` is flown from its ``since`` (its take-off for the first) up to the
        ``since`` of the next version, that step's position included; the last version
        to its landing. A cancelled version flies nothing. Pieces of one step or more
        only.
        """
        out: list[tuple[int, Trajectory]] = []
        vs = self.versions
        for k, v in enumerate(vs):
            tr = v.trajectory
            first = tr.t0 if k == 0 or v.rejoined else max(tr.t0, v.since)
            last = tr.t_end if k + 1 == len(vs) else min(tr.t_end, vs[k + 1].since)
            if v.outcome == "cancelled" or last - first < 1:
                continue
            i, n = first - tr.t0, last - tr.t0
            piece = Trajectory(first, tr.vertices[i : n + 1], ground=tr.ground_flags[i:n])
            out.append((v.number, piece))
        return out

    def flown_trajectories(self) -> dict[str, Trajectory]:
        """What the drone flies, as continuous trajectories keyed by operation id.

        One, under the operation's id, unless the drone rejoined the graph off its plan:
        the part flown before each rejoin is then keyed ``"<id>@<n>"``, ``n`` the last
        version flown in it (each part is a trajectory of its own, landing where the
        next starts).
        """
        runs: list[tuple[int, Trajectory]] = []
        by_number = {v.number: v for v in self.versions}
        for number, piece in self.flown():
            last = runs[-1][1] if runs else None
            if (
                last is not None
                and not by_number[number].rejoined
                and last.t_end <= piece.t0
                and int(last.vertices[-1]) == int(piece.vertices[0])
            ):  # (a later take-off waits on the ground)
                wait = piece.t0 - last.t_end
                verts = [*last.vertices.tolist(), *[int(piece.vertices[0])] * wait]
                verts += piece.vertices[1:].tolist()
                ground = [*last.ground_flags.tolist(), *[True] * wait]
                ground += piece.ground_flags.tolist()
                runs[-1] = (number, Trajectory(last.t0, verts, ground=ground))
            else:
                runs.append((number, piece))
        out = {f"{self.operation_id}@{n}": tr for n, tr in runs[:-1]}
        if runs:
            out[self.operation_id] = runs[-1][1]
        return out
