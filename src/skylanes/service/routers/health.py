"""``/healthz`` and ``/metrics`` (Prometheus text)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST

from skylanes.service.deps import UssDep
from skylanes.service.schemas import HealthPublic

__all__ = ["router"]

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthPublic, summary="Liveness")
def healthz(uss: UssDep) -> Any:  # noqa: ANN401
    """``ok`` and the present step."""
    return {
        "status": "ok",
        "now": uss.stamp(uss.now_step()),
        "operations_in_airspace": uss.operations_in_airspace,
        "hover": uss.settings.hover,
        "semantics": uss.settings.semantics,
        "step_seconds": uss.settings.step_seconds,
    }


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}},
    summary="Prometheus metrics",
)
def metrics(uss: UssDep) -> Response:
    """Requests, approvals, rejections by reason, planning latency."""
    return Response(uss.metrics.render(), media_type=CONTENT_TYPE_LATEST)
