"""Unit conversion at the edges: user-facing keys name their unit, the inside is SI.

Contract: :func:`to_si` takes a flat mapping whose keys may end in a unit suffix
(``shear_modulus_MPa``, ``particle_radius_mm``, ``cone_angle_deg``) and returns a
mapping with the suffix replaced by the SI key (``shear_modulus``,
``particle_radius``, ``cone_angle``) and the value converted once. Keys without a
known suffix pass through unchanged. Conversion happens here and nowhere else.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

# suffix -> (SI suffix to put back or "" to drop, factor)
_SUFFIXES: dict[str, tuple[str, float]] = {
    "_GPa": ("", 1e9),
    "_MPa": ("", 1e6),
    "_kPa": ("", 1e3),
    "_Pa": ("", 1.0),
    "_mm": ("", 1e-3),
    "_cm": ("", 1e-2),
    "_m": ("", 1.0),
    "_deg": ("", math.pi / 180.0),
    "_rad": ("", 1.0),
    "_g": ("", 1e-3),
    "_kg": ("", 1.0),
    "_s": ("", 1.0),
    "_ms": ("", 1e-3),
    "_J_m2": ("", 1.0),
    "_mJ_m2": ("", 1e-3),
    "_kg_m3": ("", 1.0),
    "_g_cm3": ("", 1e3),
    "_m_s": ("", 1.0),
}


def split_unit(key: str) -> tuple[str, float]:
    """Return the SI key and the factor that converts the value to SI."""
    # longest suffix first so that "_mJ_m2" wins over "_m2"-like endings
    for suffix in sorted(_SUFFIXES, key=len, reverse=True):
        if key.endswith(suffix):
            _, factor = _SUFFIXES[suffix]
            return key[: -len(suffix)], factor
    return key, 1.0


def to_si(values: Mapping[str, object]) -> dict[str, object]:
    """Convert a flat mapping with unit-suffixed keys to SI keys and values."""
    out: dict[str, object] = {}
    for key, value in values.items():
        si_key, factor = split_unit(key)
        if si_key in out:
            raise ValueError(f"'{key}' duplicates another key that also means '{si_key}'")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            out[si_key] = float(value) * factor
        elif isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) for v in value):
            out[si_key] = [float(v) * factor for v in value]
        else:
            out[si_key] = value
    return out
