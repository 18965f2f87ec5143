"""The static description of a simulation: scene, laws, step, capacities.

Contract: a :class:`Model` never changes during a run and is not traced: laws
(:class:`~jaxdem.contact.law.ContactLaw`), walls, enabled effects, time step,
gravity, the domain, the neighbour skin and the attraction margin. Changing any
of them recompiles; changing a parameter in :class:`~jaxdem.params.Params`
does not. Two Simulations whose models are equal field by field (and whose
other static sizes agree) run the same compiled programs
(:mod:`jaxdem.shared_programs`). Particles leaving the domain (or falling below ``remove_below_z``)
are removed: deactivated and parked outside the scene, their count reported.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .contact.law import ContactLaw
from .effects import get_effect
from .errors import ParameterError


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    dt: float
    domain_lower: tuple[float, float, float]
    domain_upper: tuple[float, float, float]
    law: ContactLaw = ContactLaw()
    walls: tuple = ()
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    effects: tuple[str, ...] = ()
    skin: float | None = None  # default: 0.3 x the largest radius
    attraction_margin: float = 0.0  # extra neighbour reach for cohesion acting across gaps [m]
    remove_below_z: float | None = None
    max_overlap_fraction: float = 0.5  # of the smaller radius; beyond it the run has exploded
    dtype: str = "float32"
    # None: chosen per scene (Simulation: all pairs when N² <= 2 x the cell count, else a cell list)
    cell_list: bool | None = None
    capacity_multiplier: float = 1.25
    # "map" (members in turn in a loop; CPU default), "unroll" (members in turn, the loop unrolled:
    # faster on the CPU, compile time grows with the batch) or "vmap" (GPU default)
    batch_mode: str | None = None

    def __post_init__(self):
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ParameterError(f"time step dt must be positive, got {self.dt}")
        lo, hi = np.asarray(self.domain_lower, float), np.asarray(self.domain_upper, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
            raise ParameterError(f"domain must satisfy lower < upper in every axis, got {lo} .. {hi}")
        if self.dtype not in ("float32", "float64"):
            raise ParameterError(f"dtype must be 'float32' or 'float64', got '{self.dtype}'")
        if self.skin is not None and self.skin <= 0:
            raise ParameterError(f"neighbour skin must be positive, got {self.skin}")
        if self.attraction_margin < 0:
            raise ParameterError(f"attraction margin must be >= 0, got {self.attraction_margin}")
        if not 0 < self.max_overlap_fraction <= 1:
            raise ParameterError(f"max_overlap_fraction must be in (0, 1], got {self.max_overlap_fraction}")
        names = [w.name for w in self.walls]
        if len(set(names)) != len(names):
            raise ParameterError(f"wall names must be unique, got {names}")
        for name in self.effects:
            get_effect(name)  # raises for unknown effects

    def wall_index(self, name: str) -> int:
        for i, w in enumerate(self.walls):
            if w.name == name:
                return i
        raise KeyError(f"no wall named '{name}'; walls are {[w.name for w in self.walls]}")

    def replace(self, **changes) -> Model:
        return dataclasses.replace(self, **changes)
