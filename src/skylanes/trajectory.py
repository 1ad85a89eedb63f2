"""Trajectories: where a drone is at every integer step (docs/model.md section 4).

A trajectory is the sequence ``(t, v_t)`` for consecutive steps ``t0 .. t0 + n``. Step
``t -> t + 1`` is a unit edge ``(v_t, v_{t+1})``, a hover (``v_t == v_{t+1}``, in the
air) or a ground stop at a station (``v_t == v_{t+1}``, landed, using no resource).
Waiting on the ground before take-off is not part of the trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from skylanes.errors import InvalidRequestError

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = ["Trajectory"]

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, eq=False, init=False)
class Trajectory:
    """A drone trajectory on the unit graph.

    Parameters
    ----------
    t0
        Take-off step.
    vertices
        ``(n + 1,)`` unit vertex at steps ``t0 .. t0 + n``.
    ground
        ``(n,)`` flags: ``ground[i]`` is true when the drone stands on the ground at
        ``vertices[i]`` during step ``t0 + i`` (only where ``vertices[i] == vertices[i+1]``).
        Defaults to all false (every stationary step is a hover).

    Examples
    --------
    >>> tr = Trajectory(3, [0, 1, 2])  # the paper's [(a,3), (b,4), (c,5)]
    >>> tr.t_end, tr.n_steps, tr.path()
    (5, 2, [(0, 3), (1, 4), (2, 5)])
    """

    t0: int
    vertices: IntArray
    ground: BoolArray | None

    def __init__(
        self, t0: int, vertices: npt.ArrayLike, ground: npt.ArrayLike | None = None
    ) -> None:
        object.__setattr__(self, "t0", t0)
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "ground", ground)
        self._normalize()

    def _normalize(self) -> None:
        try:
            verts = np.array(self.vertices, dtype=np.int64).reshape(-1)
        except (TypeError, ValueError) as exc:
            msg = f"trajectory vertices must be integers: {exc}"
            raise InvalidRequestError(msg) from exc
        if verts.shape[0] < 1:
            msg = "a trajectory needs at least one vertex"
            raise InvalidRequestError(msg)
        n = verts.shape[0] - 1
        if self.ground is None:
            ground = np.zeros(n, dtype=np.bool_)
        else:
            ground = np.array(self.ground, dtype=np.bool_).reshape(-1)
            if ground.shape[0] != n:
                msg = f"ground flags must have one entry per step ({n}), got {ground.shape[0]}"
                raise InvalidRequestError(msg)
            moving = verts[:-1] != verts[1:]
            if (ground & moving).any():
                i = int(np.flatnonzero(ground & moving)[0])
                msg = f"step {int(self.t0) + i} is marked on the ground but moves"
                raise InvalidRequestError(msg)
        if isinstance(self.t0, bool) or not isinstance(self.t0, int | np.integer):
            msg = f"take-off step t0 must be an integer, got {self.t0!r}"
            raise InvalidRequestError(msg)
        verts.flags.writeable = False
        ground.flags.writeable = False
        object.__setattr__(self, "t0", int(self.t0))
        object.__setattr__(self, "vertices", verts)
        object.__setattr__(self, "ground", ground)

    @classmethod
    def from_path(cls, path: Sequence[tuple[int, int]]) -> Trajectory:
        """Build from the paper's notation ``[(v, t), ...]`` with consecutive ``t``.

        Raises
        ------
        InvalidRequestError
            When the times are not consecutive integers.
        """
        if not path:
            msg = "a path needs at least one (vertex, time) pair"
            raise InvalidRequestError(msg)
        times = [int(t) for _, t in path]
        for i in range(1, len(times)):
            if times[i] != times[i - 1] + 1:
                msg = (
                    f"path times must be consecutive integers: step {i} goes from "
                    f"t = {times[i - 1]} to t = {times[i]}"
                )
                raise InvalidRequestError(msg)
        return cls(times[0], np.array([int(v) for v, _ in path], dtype=np.int64))

    @property
    def n_steps(self) -> int:
        """Number of steps from take-off to landing."""
        return int(self.vertices.shape[0]) - 1

    @property
    def t_end(self) -> int:
        """Landing step."""
        return self.t0 + self.n_steps

    @property
    def ground_flags(self) -> BoolArray:
        """The ground flag of every step (never ``None``)."""
        assert self.ground is not None
        return self.ground

    def path(self) -> list[tuple[int, int]]:
        """The trajectory in the paper's ``[(v, t), ...]`` notation."""
        return [(int(v), self.t0 + i) for i, v in enumerate(self.vertices)]

    def airborne(self) -> BoolArray:
        """``(n,)``: whether the drone is in the air during each step."""
        return ~self.ground_flags

    def __repr__(self) -> str:
        verts = self.vertices.tolist()
        shown = verts if len(verts) <= 12 else [*verts[:5], "...", *verts[-5:]]
        return f"Trajectory(t0={self.t0}, t_end={self.t_end}, vertices={shown})"
