"""Rungs that a run's static sizes are rounded to, so that similar runs compile the same programs.

Contract: :func:`capacity` rounds a slot count up to the next 1/8 of an octave
(at most 12.5 % more slots); :func:`length_up` and :func:`length_down` round a
positive length or time up or down to the next 1/64 of an octave (at most
1.1 %). Both are exact on their rungs (a rung maps to itself), monotone, and
the result is never on the wrong side of the input.

Why: everything static in a run is compiled into its XLA programs (list
capacities are array shapes; the time step, the neighbour cutoff, the skin and
the domain are constants), and on the CPU each program takes seconds to
compile. Two fills of the same scene (another seed, another parameter set)
differ in their largest and smallest particle by parts in 10^4 and in their
list occupancies by a few per cent, so without rungs every run compiled its
own programs, and neither the persistent compilation cache
(:mod:`jaxdem.compile_cache`) nor the programs already in the process could be
reused. Rounded to rungs, most of them are the same. Every rounding is to the
safe side: capacities and reaches up (a list holds at least what it must), the
time step down (never above the Rayleigh fraction asked for).
"""

from __future__ import annotations

import math

CAPACITY_RUNGS_PER_OCTAVE = 8
LENGTH_RUNGS_PER_OCTAVE = 64


def capacity(want: int) -> int:
    """``want`` (>= 0) rounded up to 1/8 of a power of two: 1..16 stay, 17 -> 18, 100 -> 104, 3892 -> 4096."""
    want = int(want)
    if want <= 16:
        return max(want, 0)
    step = 2 ** (int(math.log2(want)) - 3)
    return step * int(math.ceil(want / step))


def _rung(x: float, per_octave: int, up: bool) -> float:
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"a rung needs a positive finite value, got {x}")
    k = math.log2(x) * per_octave
    k = math.ceil(k - 1e-9) if up else math.floor(k + 1e-9)
    r = 2.0 ** (k / per_octave)
    # the power is rounded to the nearest double: step once more where that put it on the wrong side
    if up and r < x:
        r = 2.0 ** ((k + 1) / per_octave)
    if not up and r > x:
        r = 2.0 ** ((k - 1) / per_octave)
    return r


def length_up(x: float, per_octave: int = LENGTH_RUNGS_PER_OCTAVE) -> float:
    """The smallest rung >= ``x`` (> 0): 2 ** (k / per_octave)."""
    return _rung(float(x), per_octave, up=True)


def length_down(x: float, per_octave: int = LENGTH_RUNGS_PER_OCTAVE) -> float:
    """The largest rung <= ``x`` (> 0)."""
    return _rung(float(x), per_octave, up=False)
