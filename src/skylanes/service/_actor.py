"""Who calls the USS: the authenticated operator and its role."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Actor"]


@dataclass(frozen=True)
class Actor:
    """Who is calling: the authenticated operator."""

    id: int
    name: str
    role: str

    @property
    def is_admin(self) -> bool:
        """Whether the operator manages operators."""
        return self.role == "admin"

    @property
    def sees_traffic(self) -> bool:
        """Whether it may see others' traffic in detail (an authority or an admin)."""
        return self.role in ("admin", "authority")
