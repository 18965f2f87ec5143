"""Error types and the in-`jit` error codes of a simulation.

Contract: failures inside a jitted rollout are *values* (a bit mask in the state,
plus the first step and particle at which it was set); the rollout driver turns
them into a :class:`SimulationError` at the chunk boundary, naming the step, the
particle, the batch member and the cause. Bad user input raises
:class:`ParameterError` before anything is compiled.
"""

from __future__ import annotations

import enum

import numpy as np


class ParameterError(ValueError):
    """A parameter is outside its physical range or has the wrong shape."""


class SimulationError(RuntimeError):
    """A run stopped because its state became invalid (NaN, blown-up overlap, ...)."""

    def __init__(self, message: str, *, code: int = 0, step: int = -1, particle: int = -1, member: int = -1):
        super().__init__(message)
        self.code = code
        self.step = step
        self.particle = particle
        self.member = member


class ErrorCode(enum.IntFlag):
    """Bits of ``State.error``; several can be set at once."""

    NONE = 0
    NAN = 1  # a position, velocity or force became NaN / inf
    OVERLAP = 2  # a pair overlap exceeded the allowed fraction of the smaller radius
    NEIGHBOR_OVERFLOW = 4  # a neighbour row or cell-list buffer was too small
    WALL_OVERFLOW = 8  # a particle had more mesh triangles within reach than candidate slots
    COHESION_RANGE = 16  # the JKR attraction range exceeds the neighbour cutoff margin
    TOO_FAST = 32  # a particle moved more than the allowed fraction of its radius in one step
    PAIR_OVERFLOW = 64  # the half list (pairs i < j) had more pairs than its capacity
    WALL_LIST_OVERFLOW = 128  # more particles near a wall than its list holds
    CONTACT_SLOT_OVERFLOW = 256  # a particle had more mesh contacts at once than the wall laws' slots per particle


# overflows that ``Simulation.run`` resolves by reallocating and rerunning the chunk
LIST_OVERFLOW = (
    ErrorCode.NEIGHBOR_OVERFLOW
    | ErrorCode.WALL_OVERFLOW
    | ErrorCode.PAIR_OVERFLOW
    | ErrorCode.WALL_LIST_OVERFLOW
    | ErrorCode.CONTACT_SLOT_OVERFLOW
)


_CAUSES = {
    ErrorCode.NAN: "a position or velocity became NaN/inf (time step too large or parameters unphysical)",
    ErrorCode.OVERLAP: "an overlap exceeded the allowed fraction of the particle radius (the run exploded: "
    "time step too large, stiffness too low for the load, or particles created overlapping)",
    ErrorCode.NEIGHBOR_OVERFLOW: "the neighbour list overflowed (handled by reallocating; seen here only if "
    "reallocation failed)",
    ErrorCode.PAIR_OVERFLOW: "the half list of pairs overflowed (handled by reallocating; seen here only if "
    "reallocation failed)",
    ErrorCode.WALL_LIST_OVERFLOW: "a wall's list of nearby particles overflowed (handled by reallocating; seen "
    "here only if reallocation failed)",
    ErrorCode.CONTACT_SLOT_OVERFLOW: "a particle had more mesh contacts at once than the slots the wall laws "
    "evaluate per particle (handled by reallocating; seen here only if reallocation failed)",
    ErrorCode.WALL_OVERFLOW: "a particle had more mesh triangles within reach than its candidate slots (handled "
    "by reallocating; seen here only if reallocation failed)",
    ErrorCode.COHESION_RANGE: "the JKR attraction range exceeds the neighbour cutoff margin chosen at set-up",
    ErrorCode.TOO_FAST: "a particle moved more than the allowed fraction of its radius in one step (it could pass "
    "through another body unseen: time step too large for the velocities)",
}


def union_code(error) -> int:
    """The error bits set in any batch member: the bitwise OR of a host array of codes ``[B]``.

    The drivers decide one thing for the whole batch (reallocate, rerun, stop), so they read the union.
    """
    return int(np.bitwise_or.reduce(np.asarray(error).ravel(), initial=0))


def describe(code: int) -> str:
    """Plain-language causes of an error bit mask."""
    parts = [text for bit, text in _CAUSES.items() if code & bit]
    return "; ".join(parts) if parts else "no error"
