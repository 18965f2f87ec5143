"""The missing effects a diagnosis tries, and the bounds their strengths are fitted within.

Contract: :func:`default_candidates` lists every catalog effect (:mod:`jaxdem.study.catalog`) that a
model does not have; ``DEFAULT_BOUNDS`` holds the strength bounds of the traced candidates in the
refits (catalog units; others get (-1, 1)), also the bounds :mod:`calibrate.proof` calibrates the
verdict's effect within; ``SIZE_SPREAD_STEP`` is the step of the static candidate (``size_spread``) in
its finite difference of complete runs.
"""

from __future__ import annotations

# strength bounds of each candidate in the refits (catalog units); also what calibrate.proof adds
DEFAULT_BOUNDS = {
    "rolling_friction": (-0.1, 0.3),
    "cohesion": (0.0, 0.5),  # sqrt(J/m²)
    "air_drag": (0.0, 20.0),  # drag coefficient on the sphere's cross-section (flakes: up to ~10)
    "wall_friction": (-0.5, 0.4),
}
SIZE_SPREAD_STEP = 0.1


def default_candidates(model) -> list:
    from jaxdem.study.catalog import CATALOG

    return [name for name in CATALOG if name not in model.effects]


__all__ = ["DEFAULT_BOUNDS", "SIZE_SPREAD_STEP", "default_candidates"]
