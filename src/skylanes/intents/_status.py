"""An operational intent's identity, version, OVN and ASTM F3548 state."""

from __future__ import annotations

import base64
import hashlib
import uuid
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

from skylanes.errors import ParameterError

if TYPE_CHECKING:
    from uas_standards.astm.f3548.v21.api import OperationalIntentState

__all__ = ["OPERATION_STATES", "IntentState", "IntentStatus", "entity_id", "intent_status"]


class IntentState(StrEnum):
    """The states of an operational intent in ASTM F3548-21."""

    ACCEPTED = "Accepted"
    """Planned and shared, not yet flown."""
    ACTIVATED = "Activated"
    """Being flown."""
    NONCONFORMING = "Nonconforming"
    """The drone is outside its volumes for now, and expected to recover."""
    CONTINGENT = "Contingent"
    """The drone cannot be brought back into its volumes; the intent must end."""
    ENDED = "Ended"
    """Over: F3548 removes the intent, so no API body carries this state."""


OPERATION_STATES = {
    "accepted": IntentState.ACCEPTED,
    "activated": IntentState.ACTIVATED,
    "nonconforming": IntentState.NONCONFORMING,
    "contingent": IntentState.CONTINGENT,
    "ended": IntentState.ENDED,
}
"""The state of an operation, as skylanes names it, and its F3548 state."""


@dataclass(frozen=True)
class IntentStatus:
    """The fields of an operational intent that change over its life.

    Attributes
    ----------
    version
        F3548's ``version``: 1 for the first, one more for every change published.
    ovn
        The opaque version number of this version (43 URL-safe characters).
    state
        The F3548 state.
    """

    version: int
    ovn: str
    state: IntentState

    @property
    def api_state(self) -> OperationalIntentState | None:
        """The state as the F3548 API's type; ``None`` for Ended (no body carries it)."""
        from uas_standards.astm.f3548.v21.api import OperationalIntentState

        if self.state is IntentState.ENDED:
            return None
        return OperationalIntentState(self.state.value)


def entity_id(operation_id: str, manager: str) -> str:
    """The F3548 entity id of an operation: a UUID in version 4 form, named by both.

    It is the same for the same operation of the same manager (USS) every time, and
    differs between managers.

    Examples
    --------
    >>> eid = entity_id("op1", "skylanes")
    >>> eid == entity_id("op1", "skylanes"), eid[14], eid == entity_id("op1", "other")
    (True, '4', False)
    """
    digest = hashlib.sha256(f"{manager}\x00{operation_id}".encode()).digest()
    return str(uuid.UUID(bytes=digest[:16], version=4))


def intent_status(
    entity: str, version: int, state: str | IntentState, *, ovn: str | None = None
) -> IntentStatus:
    """The version, OVN and F3548 state of an intent from its version number and state.

    Parameters
    ----------
    entity
        The intent's entity id (:func:`entity_id`).
    version
        How many times the intent has changed since it was first published: 0 for the
        first plan, one more for every new trajectory (as
        :func:`skylanes.planners.replan` counts them) or state change. F3548's version is
        one more (its versions start at 1).
    state
        The operation's state: one of :data:`OPERATION_STATES` (``accepted``,
        ``activated``, ``nonconforming``, ``contingent``, ``ended``) or an
        :class:`IntentState`.
    ovn
        The OVN, when a DSS gave one; by default one derived from the entity id, the
        version and the state, so it changes with every version.

    Raises
    ------
    ParameterError
        A negative or non-integer version, an unknown state, or an OVN of fewer than 16 or
        more than 128 characters (F3548's bounds).

    Examples
    --------
    >>> first = intent_status("b6e6b5a4-1c0f-4a4e-9a53-6b8e8c2c3f10", 0, "accepted")
    >>> later = intent_status("b6e6b5a4-1c0f-4a4e-9a53-6b8e8c2c3f10", 1, "activated")
    >>> first.version, first.state.value, later.version, first.ovn != later.ovn
    (1, 'Accepted', 2, True)
    """
    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        msg = f"an intent's version must be a non-negative integer, got {version!r}"
        raise ParameterError(msg)
    if isinstance(state, IntentState):
        found = state
    else:
        try:
            found = OPERATION_STATES[str(state).lower()]
        except KeyError:
            known = ", ".join(OPERATION_STATES)
            msg = f"unknown operation state {state!r}: expected one of {known}"
            raise ParameterError(msg) from None
    if ovn is None:
        raw = hashlib.sha256(f"{entity}\x00{version}\x00{found.value}".encode()).digest()
        ovn = base64.urlsafe_b64encode(raw).decode().rstrip("=")
    elif not 16 <= len(ovn) <= 128:
        msg = f"an OVN has 16 to 128 characters, got {len(ovn)}"
        raise ParameterError(msg)
    return IntentStatus(version + 1, ovn, found)
