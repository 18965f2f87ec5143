"""The calibrated parameter space: names, bounds and the unconstrained transform.

Contract: a :class:`ParameterSpace` holds the calibrated parameters (SI keys of
:data:`jaxdem.materials.CALIBRATABLE` and the ``wall_*`` variants) with finite
bounds ``lo < hi`` inside each parameter's physical range. The optimiser works
on unconstrained ``u``; ``theta = lo + (hi - lo) * sigmoid(u)`` maps it into the
open box, so no iterate can leave the bounds and the map is smooth everywhere.
``to_unconstrained`` is its inverse (points on a bound are pulled inside by a
relative ``1e-6`` so the logit stays finite). Both work on numpy and JAX
arrays with the parameters on the last axis.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxdem.errors import ParameterError
from jaxdem.params import check_range

# SI key -> the name its physical range is checked under (jaxdem.params ranges)
RANGE_NAME = {
    "poisson": "poisson",
    "shear_modulus": "shear_modulus",
    "restitution": "restitution",
    "static_friction": "static_friction",
    "rolling_friction": "rolling_friction",
    "surface_energy": "surface_energy",
    "wall_restitution": "restitution",
    "wall_static_friction": "static_friction",
    "wall_rolling_friction": "rolling_friction",
    "wall_surface_energy": "surface_energy",
}
# user key (unit in the name) -> (SI key, factor to SI)
USER_KEYS = {
    "poisson": ("poisson", 1.0),
    "shear_modulus_MPa": ("shear_modulus", 1e6),
    "restitution": ("restitution", 1.0),
    "static_friction": ("static_friction", 1.0),
    "rolling_friction": ("rolling_friction", 1.0),
    "jkr_surface_energy_J_m2": ("surface_energy", 1.0),
    "wall_restitution": ("wall_restitution", 1.0),
    "wall_static_friction": ("wall_static_friction", 1.0),
    "wall_rolling_friction": ("wall_rolling_friction", 1.0),
    "wall_surface_energy_J_m2": ("wall_surface_energy", 1.0),
}
SI_TO_USER = {si: (user, factor) for user, (si, factor) in USER_KEYS.items()}
DEFAULT_CALIBRATED = ("static_friction", "rolling_friction", "surface_energy", "restitution")
_EDGE = 1e-6


def user_name(name: str) -> tuple[str, float]:
    """(user key, SI value per user unit) of a calibrated name; effect strengths keep their name."""
    return SI_TO_USER.get(name, (name, 1.0))


@dataclasses.dataclass(frozen=True)
class ParameterSpace:
    names: tuple  # SI keys, in optimiser order
    lower: tuple  # SI
    upper: tuple  # SI

    def __post_init__(self):
        if not self.names:
            raise ParameterError("no parameters to calibrate")
        if len(set(self.names)) != len(self.names):
            raise ParameterError(f"a calibrated parameter is listed twice: {list(self.names)}")
        for name, lo, hi in zip(self.names, self.lower, self.upper, strict=True):
            if name.startswith("effects."):
                _check_effect(name, lo, hi)
                continue
            if name not in RANGE_NAME:
                raise ParameterError(f"'{name}' cannot be calibrated; calibratable: {', '.join(RANGE_NAME)}")
            if not (np.isfinite(lo) and np.isfinite(hi)):
                raise ParameterError(f"bounds of '{name}' must be finite, got [{lo}, {hi}]")
            if not lo < hi:
                raise ParameterError(f"bounds of '{name}' are inverted or empty: [{lo:g}, {hi:g}] (need lower < upper)")
            for value in (lo, hi):
                # a bound on the edge of an open physical range (e = 0) is allowed: iterates stay inside
                inner = lo + _EDGE * (hi - lo) if value == lo else hi - _EDGE * (hi - lo)
                try:
                    check_range(RANGE_NAME[name], inner)
                except ParameterError as e:
                    raise ParameterError(f"bounds of '{name}' [{lo:g}, {hi:g}] leave its physical range: {e}") from None

    @property
    def size(self) -> int:
        return len(self.names)

    def arrays(self, xp=np):
        return xp.asarray(self.lower, dtype=float), xp.asarray(self.upper, dtype=float)

    def to_theta(self, u, xp=np):
        lo, hi = self.arrays(xp)
        return lo + (hi - lo) / (1.0 + xp.exp(-u))

    def to_unconstrained(self, theta):
        lo, hi = self.arrays()
        f = (np.asarray(theta, float) - lo) / (hi - lo)
        f = np.clip(f, _EDGE, 1.0 - _EDGE)
        return np.log(f) - np.log1p(-f)

    def dtheta_du(self, u):
        """Diagonal of the Jacobian d theta / d u (chain rule for gradients in u)."""
        lo, hi = self.arrays()
        s = 1.0 / (1.0 + np.exp(-np.asarray(u, float)))
        return (hi - lo) * s * (1.0 - s)

    def user_name(self, name: str) -> tuple[str, float]:
        return user_name(name)

    def as_dict(self, theta) -> dict:
        return {n: float(v) for n, v in zip(self.names, np.asarray(theta, float), strict=True)}

    def user_dict(self, theta) -> dict:
        """The same values under user keys (units in the names)."""
        out = {}
        for n, v in zip(self.names, np.asarray(theta, float), strict=True):
            user, factor = self.user_name(n)
            out[user] = v / factor
        return out

    def sample(self, n: int, seed: int) -> np.ndarray:
        """``n`` space-filling starting points (Latin hypercube, seeded), shape [n, P]."""
        rng = np.random.default_rng(seed)
        lo, hi = self.arrays()
        strata = np.stack([rng.permutation(n) for _ in range(self.size)], axis=1)
        f = (strata + rng.uniform(0.15, 0.85, size=strata.shape)) / n
        return lo + (hi - lo) * f


def _check_effect(name: str, lo: float, hi: float) -> None:
    """An effect strength: a catalog entry that is traced, with finite, ordered bounds."""
    from jaxdem.study.catalog import get_entry

    try:
        entry = get_entry(name[len("effects.") :])
    except (KeyError, ParameterError) as e:
        raise ParameterError(f"'{name}': {e}") from None
    if not entry.traced:
        raise ParameterError(
            f"'{name}' changes static quantities ({entry.target}) and cannot be calibrated by gradient; "
            "fix its strength in the model instead"
        )
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ParameterError(f"bounds of '{name}' must be finite with lower < upper, got [{lo}, {hi}]")
