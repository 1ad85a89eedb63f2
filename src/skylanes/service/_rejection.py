"""A refused request as the service tells it to its operator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["UssRejection"]


@dataclass(frozen=True)
class UssRejection:
    """A rejected request, ready to be told to its operator."""

    kind: str
    reason: str
    message: str
    conflict: dict[str, Any] | None = None
    zone: str | None = None
    zones: tuple[str, ...] = ()
