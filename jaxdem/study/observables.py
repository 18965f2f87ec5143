"""The measurable quantities of a study: names, units, and how to read them off a simulated run.

Contract: :data:`OBSERVABLES` maps an observable name (the unit is in the
name, as everywhere at jaxdem's edges) to an :class:`Observable`: its unit, the
units a measurement file may use instead (with the factor to the observable's
unit), a plain-language label, and ``simulated(member, run)`` which reads the
value off one member of a ``run_aor`` result (``member`` = an entry of
``result["members"]``, ``run`` = the result, ``sample_mass_kg`` = the
experiment's sample mass; SI inside, converted here).
``None`` means the run gives no value (a funnel that did not empty has no
discharge time).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable


@dataclasses.dataclass(frozen=True)
class Observable:
    name: str
    unit: str
    units: dict  # accepted unit spelling -> factor to ``unit``
    label: str
    simulated: Callable  # (member dict, run dict, experiment sample mass kg) -> float | None


def _mass_on_pad_g(member, run, sample_mass_kg):
    # Reported for the experiment's sample: the simulated fraction on the pad times the
    # experiment's sample mass, so that a run with fewer particles (a count override) stays comparable.
    # Without an override the two masses agree to within half a particle.
    sim_mass = run["particles"]["sample_mass_kg"]
    return 1e3 * member["mass_on_pad_kg"] * (sample_mass_kg or sim_mass) / sim_mass


_DEG = {"deg": 1.0, "°": 1.0, "degree": 1.0, "degrees": 1.0, "rad": 180.0 / math.pi}

OBSERVABLES: dict[str, Observable] = {
    o.name: o
    for o in (
        Observable("aor_formula_deg", "deg", _DEG, "AoR (formula)", lambda m, r, M: m["aor_formula_deg"]),
        Observable("aor_image_deg", "deg", _DEG, "AoR (image)", lambda m, r, M: m["aor_image_deg"]),
        Observable(
            "heap_height_mm",
            "mm",
            {"mm": 1.0, "cm": 10.0, "m": 1e3},
            "heap height",
            lambda m, r, M: 1e3 * m["heap_height_m"],
        ),
        Observable(
            "bulk_density_kg_m3",
            "kg/m3",
            {"kg/m3": 1.0, "kg/m^3": 1.0, "kg m-3": 1.0, "g/cm3": 1e3, "g/cm^3": 1e3, "g/l": 1.0, "g/L": 1.0},
            "heap bulk density",
            lambda m, r, M: m["bulk_density_kg_m3"],
        ),
        Observable(
            "discharge_time_s",
            "s",
            {"s": 1.0, "ms": 1e-3},
            "discharge time",
            lambda m, r, M: m["discharge_time_s"],
        ),
        Observable("mass_on_pad_g", "g", {"g": 1.0, "kg": 1e3}, "mass on the pad", _mass_on_pad_g),
    )
}


def simulated_values(member: dict, run: dict, sample_mass_kg: float | None = None) -> dict:
    """Every observable of one simulated member, in the observables' units (None where undefined)."""
    out = {}
    for name, obs in OBSERVABLES.items():
        value = obs.simulated(member, run, sample_mass_kg)
        out[name] = None if value is None or not math.isfinite(float(value)) else float(value)
    return out
