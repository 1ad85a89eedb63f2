"""VALIDATE_PATH (paper Algorithm 1): approve an operator's trajectory, and allocate it.

The paper checks that every edge of the path is in the space-time graph at its step.
Here a proposed trajectory is approved when every step is legal (a unit edge, a hover or a
ground stop) and every resource it uses is available at its step. With ``allocate=True``
approval and allocation are one atomic act (as the USS does it); by default the airspace
is only read. A rejection names the first conflicting step, the resource, and the
operation holding the resource that blocks it, or the zone that blocks it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from skylanes.errors import InvalidRequestError
from skylanes.planners._zones import conflict_rejection
from skylanes.plans import Plan, Rejection
from skylanes.requests import PathRequest

if TYPE_CHECKING:
    from skylanes.airspace import Airspace
    from skylanes.trajectory import Trajectory

__all__ = ["validate_path"]


def validate_path(
    airspace: Airspace,
    operation_id: str | PathRequest,
    trajectory: Trajectory | None = None,
    *,
    allocate: bool = False,
) -> Plan | Rejection:
    """Validate ``trajectory`` against ``airspace``; allocate it if asked and it is free.

    Parameters
    ----------
    airspace
        The airspace; read only, unless ``allocate``.
    operation_id
        Id of the operation, or a whole :class:`~skylanes.requests.PathRequest` (then
        leave ``trajectory`` out).
    trajectory
        The proposed trajectory.
    allocate
        Also allocate an approved trajectory under ``operation_id``, in the same act. By
        default the airspace is not changed.

    Returns
    -------
    Plan or Rejection
        A :class:`Rejection` with reason ``conflict`` names the first conflict; one with
        reason ``zone`` the zone the trajectory enters while it is active (in
        ``zone`` and ``conflict.zone``).

    Raises
    ------
    InvalidRequestError
        Illegal steps, unknown vertices, a take-off before the airspace's ``now``, or
        (with ``allocate``) an operation id already in use.

    Examples
    --------
    >>> from skylanes.airspace import Airspace
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> from skylanes.trajectory import Trajectory
    >>> unit = build_unit_graph(load_map("grid:1x2:20"), d=10)
    >>> air = Airspace(unit)
    >>> validate_path(air, "a", Trajectory(0, [0, 2, 1]), allocate=True).approved
    True
    >>> validate_path(air, "b", Trajectory(1, [0, 2, 1]), allocate=True).approved  # d behind a
    True
    >>> # c flies 1 -> 2 at step 1: a is on the reverse lane (allowed), b comes head-on
    >>> r = validate_path(air, "c", Trajectory(1, [1, 2, 0]))
    >>> r.reason.value, r.conflict.step, r.conflict.holder
    ('conflict', 1, 'b')
    """
    if isinstance(operation_id, PathRequest):
        if trajectory is not None:
            msg = "give a PathRequest or an operation id and a trajectory, not both"
            raise InvalidRequestError(msg)
        request = operation_id
        operation_id, trajectory = request.operation_id, request.trajectory
    if trajectory is None:
        msg = "validate_path needs a trajectory"
        raise InvalidRequestError(msg)
    conflict = airspace.first_conflict(trajectory)
    if conflict is not None:
        return conflict_rejection(operation_id, conflict)
    if allocate:
        airspace.allocate(operation_id, trajectory)
    return Plan(operation_id=operation_id, trajectory=trajectory)
