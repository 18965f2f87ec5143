"""The missing effects a diagnosis tries, and the bounds their strengths are fitted within.

Contract: :func:`default_candidates` lists every catalog effect (:mod:`jaxdem.study.catalog`) that a
model does not have, then every effect its plug-ins registered that it does not switch on (a user's
own effect is a candidate like the built-in ones); :func:`candidate_bounds` gives the strength bounds
a candidate is tried and refitted within (catalog effects: ``DEFAULT_BOUNDS``, in catalog units; a
plug-in: the ``strength_bounds`` it declared with ``register_effect``; none declared is an error,
raised before anything runs, since a user's parameter has a scale the engine cannot guess), also the
bounds :mod:`calibrate.proof` calibrates the verdict's effect within; ``SIZE_SPREAD_STEP`` is the step
of the static candidate (``size_spread``) in its finite difference of complete runs.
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

    names = [name for name in CATALOG if name not in model.effects]
    return names + [n for n in model.plugin_effects if n not in model.effects and n not in names]


def candidate_bounds(name: str) -> tuple:
    """(low, high) of candidate ``name``'s strength; ParameterError for a plug-in that declared none."""
    from jaxdem.errors import ParameterError
    from jaxdem.study.catalog import CATALOG, get_entry

    if name in DEFAULT_BOUNDS:
        return DEFAULT_BOUNDS[name]
    get_entry(name)  # an unknown name is refused here, as everywhere
    if name in CATALOG:  # a static catalog effect (size_spread): stepped, not bounded
        raise ParameterError(f"candidate '{name}' is stepped by finite differences and has no strength bounds")
    from jaxdem.effects import get_effect

    effect = get_effect(name)
    if effect.strength_bounds is None:
        raise ParameterError(
            f"candidate '{name}' (a plug-in) declares no strength bounds: register it with "
            f"register_effect(..., strength_bounds=(low, high)) in the unit of its strength "
            f"'{effect.strength}', the range a diagnosis may try it in"
        )
    return effect.strength_bounds


__all__ = ["DEFAULT_BOUNDS", "SIZE_SPREAD_STEP", "candidate_bounds", "default_candidates"]
