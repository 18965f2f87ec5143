"""Composition of the contact laws into the interaction of one pair.

Contract: :func:`pair_interaction` maps (geometry, constants, history, extra
pair-effect parameters) of ONE pair to (force on i [3], torque on i [3], new
history). The pipeline is: a normal law (Hertz or JKR) gives the normal force,
the friction-limiting load and the contact radius; the Mindlin tangential law
and the rolling law use them; registered pair effects
(:mod:`jaxdem.effects`) add their own force and torque. A :class:`ContactLaw`
is static (a model choice); everything numeric is traced.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .geometry import ContactGeometry, ContactHistory, PairConstants
from .hertz_mindlin import hertz_normal, mindlin_tangential
from .jkr import jkr_normal
from .rolling import constant_torque, epsd

NORMAL_LAWS = {"hertz": hertz_normal, "jkr": jkr_normal}
ROLLING_LAWS = ("none", "constant_torque", "epsd")


@dataclasses.dataclass(frozen=True)
class ContactLaw:
    """Static choice of laws. ``rolling_radius='auto'`` means EDEM's contact
    distance for constant torque and R* for EPSD (their original papers)."""

    normal: str = "hertz"
    rolling: str = "constant_torque"
    rolling_radius: str = "auto"

    def __post_init__(self):
        if self.normal not in NORMAL_LAWS:
            raise ValueError(f"unknown normal law '{self.normal}', choose from {sorted(NORMAL_LAWS)}")
        if self.rolling not in ROLLING_LAWS:
            raise ValueError(f"unknown rolling law '{self.rolling}', choose from {list(ROLLING_LAWS)}")
        if self.rolling_radius not in ("auto", "contact", "effective"):
            raise ValueError(f"unknown rolling radius '{self.rolling_radius}' (auto, contact, effective)")

    @property
    def radius_convention(self) -> str:
        if self.rolling_radius != "auto":
            return self.rolling_radius
        return "effective" if self.rolling == "epsd" else "contact"


def cross(a, b):
    """Cross product over the last axis (written out: faster than jnp.cross on CPU)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def pair_interaction(
    law: ContactLaw,
    g: ContactGeometry,
    c: PairConstants,
    history: ContactHistory,
    dt,
    pair_effects=(),
):
    """Force and torque on body *i* of one pair, and the pair's new history.

    ``pair_effects`` is a sequence of ``(fn, params)`` with
    ``fn(geometry, constants, normal_result, params) -> (force [3], torque [3])``.
    """
    normal = NORMAL_LAWS[law.normal](g, c)
    f_t, xi = mindlin_tangential(g, c, normal, history.tangential, dt)
    force = -normal.force * g.normal + f_t
    torque = g.lever * cross(g.normal, f_t)
    spring = history.rolling
    if law.rolling == "constant_torque":
        torque = torque + constant_torque(g, c, normal, dt, law.radius_convention, tangential_torque=torque)
    elif law.rolling == "epsd":
        t_r, spring = epsd(g, c, normal, spring, dt, law.radius_convention)
        torque = torque + t_r
    for fn, params in pair_effects:
        f_e, t_e = fn(g, c, normal, params)
        force = force + f_e
        torque = torque + t_e
    return force, torque, ContactHistory(xi, spring), normal
