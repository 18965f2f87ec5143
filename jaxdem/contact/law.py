"""Composition of the contact laws into the interaction of one pair.

Contract: :func:`pair_interaction` maps (geometry, constants, history, extra
pair-effect parameters) of ONE pair to (force on i [3], torque on i [3], new
history); :func:`pair_interaction_both` also returns the torque on the other
particle j (the force on j is exactly minus the force on i), so that a
particle pair is evaluated once for both of its particles. The pipeline is:
a normal law (Hertz or JKR) gives the normal force, the friction-limiting load
and the contact radius; the Mindlin tangential law and the rolling law use
them; registered pair effects (:mod:`jaxdem.effects`) add their own force and
torque. A :class:`ContactLaw`
is static (a model choice); everything numeric is traced.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .geometry import ContactGeometry, ContactHistory, PairConstants
from .hertz_mindlin import FRICTION_RULES, hertz_normal, mindlin_tangential
from .jkr import jkr_normal
from .rolling import constant_torque, epsd

NORMAL_LAWS = {"hertz": hertz_normal, "jkr": jkr_normal}
ROLLING_LAWS = ("none", "constant_torque", "epsd")


CONTACT_VARIANTS = ("jaxdem", "liggghts")  # named sets of the switches below (ContactLaw.variant)


@dataclasses.dataclass(frozen=True)
class ContactLaw:
    """Static choice of laws. ``rolling_radius='auto'`` means EDEM's contact
    distance for constant torque and R* for EPSD (their original papers).

    ``rolling_hold`` and ``rolling_twist`` select the constant-torque variant
    (:mod:`jaxdem.contact.rolling`): the defaults hold a sphere at rest exactly
    and resist relative spin about the normal too; ``False, False`` is
    LIGGGHTS' ``cdt``. ``friction_rule`` is ``"elastic_load"`` (jaxdem's
    Coulomb limit) or ``"liggghts"`` (:mod:`jaxdem.contact.hertz_mindlin`)."""

    normal: str = "hertz"
    rolling: str = "constant_torque"
    rolling_radius: str = "auto"
    rolling_hold: bool = True
    rolling_twist: bool = True
    friction_rule: str = "elastic_load"

    def __post_init__(self):
        if self.normal not in NORMAL_LAWS:
            raise ValueError(f"unknown normal law '{self.normal}', choose from {sorted(NORMAL_LAWS)}")
        if self.rolling not in ROLLING_LAWS:
            raise ValueError(f"unknown rolling law '{self.rolling}', choose from {list(ROLLING_LAWS)}")
        if self.rolling_radius not in ("auto", "contact", "effective"):
            raise ValueError(f"unknown rolling radius '{self.rolling_radius}' (auto, contact, effective)")
        if self.friction_rule not in FRICTION_RULES:
            raise ValueError(f"unknown friction rule '{self.friction_rule}', choose from {list(FRICTION_RULES)}")

    @classmethod
    def variant(cls, name: str, normal: str = "hertz", rolling: str = "constant_torque") -> ContactLaw:
        """The law of a named code, for parameters calibrated there.

        ``"jaxdem"``: the defaults (EDEM's contact-point lever for constant torque, static hold,
        twisting resisted, Coulomb limit on the elastic load). ``"liggghts"``: LIGGGHTS 3.8's
        granular models -- ``cdt`` rolling (lever R*, no hold, no twisting resistance) and its
        Coulomb rule; on the cross-check funnel this law reproduces LIGGGHTS' heaps
        (docs/liggghts_crosscheck.md, session 19), where jaxdem's own gives them ~17 % taller."""
        if name not in CONTACT_VARIANTS:
            raise ValueError(f"unknown contact variant '{name}', choose from {list(CONTACT_VARIANTS)}")
        if name == "jaxdem":
            return cls(normal=normal, rolling=rolling)
        return cls(
            normal=normal,
            rolling=rolling,
            rolling_radius="effective",
            rolling_hold=False,
            rolling_twist=False,
            friction_rule="liggghts",
        )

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


def half_list_supported(law: ContactLaw) -> bool:
    """Whether one evaluation per pair gives both particles' torques and one history.

    Not for EPSD rolling with the contact-point lever: its spring stiffness and
    limit use l_i for particle i and l_j for j, so the two particles carry
    different springs (two histories per pair)."""
    return not (law.rolling == "epsd" and law.radius_convention == "contact")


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
    force, torque, _, history, normal = _interaction(law, g, None, c, history, dt, pair_effects)
    return force, torque, history, normal


def pair_interaction_both(
    law: ContactLaw,
    g: ContactGeometry,
    lever_j,
    c: PairConstants,
    history: ContactHistory,
    dt,
    pair_effects=(),
):
    """Force on *i*, torques on *i* and *j*, and the new history of one particle pair.

    ``g`` is written from *i* (normal from i to j, lever l_i) and ``lever_j`` is
    l_j; the force on *j* is minus the returned force. The torques are those
    that the same law evaluated from *j*'s side (normal -n, lever l_j, history
    -ξ) gives, written without a second evaluation: the tangential force acts
    at the contact point (τ_j = l_j n × F_t); constant-torque rolling is
    limited and stopped with *j*'s own lever and tangential torque; EPSD with
    the effective radius is a couple (τ_j = -τ_i, and the spring is odd in the
    normal, so one history serves both). A pair effect's torque on *j* is minus
    its torque on *i* (a couple: exact for central and couple effects), unless
    the effect returns a third value, its torque on *j*.
    Requires :func:`half_list_supported`.
    """
    return _interaction(law, g, lever_j, c, history, dt, pair_effects)


def _interaction(law, g, lever_j, c, history, dt, pair_effects):
    both = lever_j is not None
    normal = NORMAL_LAWS[law.normal](g, c)
    f_t, xi = mindlin_tangential(g, c, normal, history.tangential, dt, law.friction_rule)
    force = -normal.force * g.normal + f_t
    n_cross_f = cross(g.normal, f_t)
    torque = g.lever * n_cross_f
    torque_j = lever_j * n_cross_f if both else None
    spring = history.rolling
    if law.rolling == "constant_torque":
        variant = dict(hold=law.rolling_hold, twist=law.rolling_twist)
        t_r = constant_torque(g, c, normal, dt, law.radius_convention, tangential_torque=torque, **variant)
        if both:
            g_j = g._replace(lever=lever_j, rel_angular_velocity=-g.rel_angular_velocity)
            t_j = constant_torque(g_j, c, normal, dt, law.radius_convention, tangential_torque=torque_j, **variant)
            torque_j = torque_j + t_j
        torque = torque + t_r
    elif law.rolling == "epsd":
        if both and not half_list_supported(law):
            raise ValueError("EPSD rolling with the contact-point lever needs one history per particle of a pair")
        t_r, spring = epsd(g, c, normal, spring, dt, law.radius_convention)
        torque = torque + t_r
        if both:
            torque_j = torque_j - t_r
    for fn, params in pair_effects:
        out = fn(g, c, normal, params)
        force = force + out[0]
        torque = torque + out[1]
        if both:
            torque_j = torque_j + (out[2] if len(out) > 2 else -out[1])
    return force, torque, torque_j, ContactHistory(xi, spring), normal
