"""Operations as ASTM F3548-21 operational intents: 4D volumes that contain a trajectory.

:func:`envelope` cuts a trajectory's time into pieces and gives each a volume (a polygon,
a height range, a time window) that holds every position of the piece with the margin
``d / 2``, within F3548's budget of 10,000 vertices per intent. :func:`operational_intent`
turns an operation into the standard's ``OperationalIntent`` (InterUSS's
``uas-standards`` types), in WGS84 with altitudes through the map's offset
(:class:`IntentConfig`); :func:`intent_status` gives its version, OVN and state
(docs/f3548.md).

Examples
--------
>>> from skylanes.intents import envelope
>>> env = envelope([[0, 0, 0], [10, 0, 0], [10, 0, 0]], 0, 5.0)
>>> env.n_vertices <= 10_000, env.t_start, env.t_end
(True, 0.0, 2.0)
"""

from __future__ import annotations

from skylanes.intents._envelope import (
    MAX_SUBSTEPS,
    MAX_VERTICES,
    QUAD_SEGS,
    TOLERANCE_M,
    Envelope,
    EnvelopeVolume,
    envelope,
)
from skylanes.intents._intent import (
    IntentConfig,
    Operation,
    ScheduledIntent,
    intent_from_envelope,
    operation_envelope,
    operational_intent,
    parse_instant,
    schedule_intents,
)
from skylanes.intents._status import (
    OPERATION_STATES,
    IntentState,
    IntentStatus,
    entity_id,
    intent_status,
)

__all__ = [
    "MAX_SUBSTEPS",
    "MAX_VERTICES",
    "OPERATION_STATES",
    "QUAD_SEGS",
    "TOLERANCE_M",
    "Envelope",
    "EnvelopeVolume",
    "IntentConfig",
    "IntentState",
    "IntentStatus",
    "Operation",
    "ScheduledIntent",
    "entity_id",
    "envelope",
    "intent_from_envelope",
    "intent_status",
    "operation_envelope",
    "operational_intent",
    "parse_instant",
    "schedule_intents",
]
