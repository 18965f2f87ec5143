"""Total force and torque on every particle: pairs, walls, effects, gravity.

Contract: :func:`compute` takes the static :class:`~jaxdem.model.Model`, the
traced :class:`~jaxdem.params.Params` and the :class:`~jaxdem.state.State` of ONE
member and returns a :class:`ForceResult`. Pair laws are evaluated on the
neighbour rows [N, K] (both orders of each pair, summed per row: no scatter),
wall laws on each wall's slots [N, S]; both through the single-pair
:func:`~jaxdem.contact.law.pair_interaction`, vmapped here and nowhere else.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .contact.geometry import ContactGeometry, ContactHistory, PairConstants, pair_constants
from .contact.law import cross, pair_interaction
from .effects import BodyContext, get_effect
from .safe_math import row_max, row_sum, safe_divide, safe_norm


class ForceResult(NamedTuple):
    force: jax.Array  # [N, 3] including gravity
    torque: jax.Array  # [N, 3]
    history: ContactHistory  # [N, K, 3]
    wall_histories: tuple  # ContactHistory [N, S, 3] per wall
    overlap_ratio: jax.Array  # [N] largest overlap / smaller radius over the particle's contacts
    n_contacts: jax.Array  # [N] active pair contacts (for coordination numbers)


def masses(params, state):
    density = params.particles.density[state.type_id]
    mass = density * (4.0 / 3.0) * jnp.pi * state.radius**3
    return mass, 0.4 * mass * state.radius**2


def _gather_constants(table: PairConstants, rows, cols, single_type: bool) -> PairConstants:
    if single_type:  # one particle type: broadcast scalars instead of gathering
        return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x[0, 0], jnp.shape(rows)), table)
    return jax.tree_util.tree_map(lambda x: x[rows, cols], table)


def _pair_effects(model, params, kind):
    out = []
    for name in model.effects:
        effect = get_effect(name)
        if effect.kind == kind:
            out.append((effect, effect.resolve(params.effects.get(name), params.particles.density.dtype)))
    return out


def _interact(model, geometry, constants, history, effects):
    pair_fx = [(e.fn, p) for e, p in effects]

    def one(g, c, h):
        return pair_interaction(model.law, g, c, h, model.dt, pair_fx)

    force, torque, new_history, normal = jax.vmap(jax.vmap(one))(geometry, constants, history)
    # one reduction of the stacked [N, K, 6] array: each reduction of a per-slot
    # output is a separate XLA CPU loop that recomputes the law's cheap parts
    both = jnp.where(geometry.in_range[..., None], jnp.concatenate([force, torque], axis=-1), 0.0)
    total = row_sum(both)
    return total[:, :3], total[:, 3:], new_history, normal


def particle_pairs(model, params, state, mass, inertia, pair_effects):
    N = state.position.shape[0]
    idx = state.nbrs.idx
    j = jnp.minimum(idx, N - 1)
    dx = state.position[j] - state.position[:, None, :]
    dist = safe_norm(dx)
    normal = safe_divide(dx, dist[..., None])
    r_i, r_j = state.radius[:, None], state.radius[j]
    overlap = r_i + r_j - dist
    lever_i, lever_j = r_i - 0.5 * overlap, r_j - 0.5 * overlap
    w_i, w_j = state.angular_velocity[:, None, :], state.angular_velocity[j]
    # self + other written symmetrically so that the (j, i) row is the exact negative
    spin = lever_i[..., None] * cross(w_i, normal) + lever_j[..., None] * cross(w_j, normal)
    rel_velocity = (state.velocity[:, None, :] - state.velocity[j]) + spin
    m_i, m_j = mass[:, None], mass[j]
    i_i, i_j = inertia[:, None], inertia[j]
    in_range = (idx < N) & state.active[:, None] & state.active[j] & (dist > 0)
    geometry = ContactGeometry(
        overlap=overlap,
        normal=normal,
        rel_velocity=rel_velocity,
        rel_angular_velocity=w_i - w_j,
        radius_eff=r_i * r_j / (r_i + r_j),
        mass_eff=m_i * m_j / (m_i + m_j),
        inertia_eff=i_i * i_j / (i_i + i_j),
        rolling_inertia=1.0 / (1.0 / (i_i + m_i * lever_i**2) + 1.0 / (i_j + m_j * lever_j**2)),
        lever=lever_i,
        in_range=in_range,
    )
    p = params.particles
    table = pair_constants(
        p.shear_modulus[:, None], p.poisson[:, None], p.shear_modulus[None, :], p.poisson[None, :], params.pp
    )
    rows = jnp.broadcast_to(state.type_id[:, None], idx.shape)
    constants = _gather_constants(table, rows, state.type_id[j], params.n_types == 1)
    force, torque, history, normal_result = _interact(model, geometry, constants, state.history, pair_effects)
    ratio = jnp.where(normal_result.active, overlap / jnp.minimum(r_i, r_j), 0.0)
    return force, torque, history, row_max(ratio), row_sum(normal_result.active.astype(jnp.int32))


def wall_contacts(model, params, state, mass, inertia, wall_aux, pair_effects):
    """All walls at once: their slots are concatenated into one [N, S] set so that
    the laws run as one fused computation instead of one per wall."""
    if not model.walls:
        zero = jnp.zeros_like(state.position)
        return zero, zero, (), jnp.zeros_like(state.radius)
    distance, normal, valid, velocity, material, sizes = [], [], [], [], [], []
    for wall, ws, aux in zip(model.walls, state.walls, wall_aux, strict=True):
        c = wall.contacts(state.position, state.radius, ws.offset, model.attraction_margin, aux, ws.candidates)
        S = c.distance.shape[1]
        distance.append(c.distance)
        normal.append(-c.normal)  # from the particle towards the wall
        valid.append(c.valid & (ws.enabled > 0.5))
        velocity.append(jnp.broadcast_to(ws.velocity, (S, 3)))
        material += [wall.material] * S
        sizes.append(S)
    distance, normal, valid = (jnp.concatenate(x, axis=1) for x in (distance, normal, valid))
    velocity = jnp.concatenate(velocity, axis=0)  # [S, 3]
    history = jax.tree_util.tree_map(lambda *h: jnp.concatenate(h, axis=1), *[ws.history for ws in state.walls])
    radius = state.radius[:, None]
    overlap = radius - distance
    lever = radius - overlap
    spin = lever[..., None] * cross(state.angular_velocity[:, None, :], normal)
    shape = overlap.shape
    geometry = ContactGeometry(
        overlap=overlap,
        normal=normal,
        rel_velocity=state.velocity[:, None, :] + spin - velocity,
        rel_angular_velocity=jnp.broadcast_to(state.angular_velocity[:, None, :], normal.shape),
        radius_eff=jnp.broadcast_to(radius, shape),
        mass_eff=jnp.broadcast_to(mass[:, None], shape),
        inertia_eff=jnp.broadcast_to(inertia[:, None], shape),
        rolling_inertia=inertia[:, None] + mass[:, None] * lever**2,
        lever=lever,
        in_range=valid & state.active[:, None],
    )
    p, w = params.particles, params.walls
    table = pair_constants(
        p.shear_modulus[:, None], p.poisson[:, None], w.shear_modulus[None, :], w.poisson[None, :], params.pw
    )
    rows = jnp.broadcast_to(state.type_id[:, None], shape)
    cols = jnp.broadcast_to(jnp.asarray(material, jnp.int32)[None, :], shape)
    single = params.n_types == 1 and params.n_wall_materials == 1
    constants = _gather_constants(table, rows, cols, single)
    f, t, h, normal_result = _interact(model, geometry, constants, history, pair_effects)
    ratio = row_max(jnp.where(normal_result.active, overlap / radius, 0.0))
    splits = list(np.cumsum(sizes)[:-1])
    parts = [jnp.split(x, splits, axis=1) for x in h]
    histories = tuple(ContactHistory(*pieces) for pieces in zip(*parts, strict=True))
    return f, t, histories, ratio


def _column(interaction, material: int):
    return jax.tree_util.tree_map(lambda x: x[:, material], interaction)


def compute(model, params, state, wall_aux) -> ForceResult:
    mass, inertia = masses(params, state)
    pair_effects = _pair_effects(model, params, "pair")
    f_p, t_p, history, ratio_p, n_contacts = particle_pairs(model, params, state, mass, inertia, pair_effects)
    f_w, t_w, wall_histories, ratio_w = wall_contacts(model, params, state, mass, inertia, wall_aux, pair_effects)
    force = f_p + f_w + mass[:, None] * jnp.asarray(model.gravity, mass.dtype)
    torque = t_p + t_w
    ctx = BodyContext(
        state.position, state.velocity, state.angular_velocity, state.radius, mass, state.type_id, state.active
    )
    for effect, p in _pair_effects(model, params, "body"):
        f_e, t_e = effect.fn(ctx, p)
        force = force + f_e
        if t_e is not None:
            torque = torque + t_e
    active = state.active[:, None]
    return ForceResult(
        force=jnp.where(active, force, 0.0),
        torque=jnp.where(active, torque, 0.0),
        history=history,
        wall_histories=wall_histories,
        overlap_ratio=jnp.maximum(ratio_p, ratio_w),
        n_contacts=n_contacts,
    )
