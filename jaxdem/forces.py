"""Total force and torque on every particle: pairs, walls, effects, gravity.

Contract: :func:`compute` takes the static :class:`~jaxdem.model.Model`, the
traced :class:`~jaxdem.params.Params` and the :class:`~jaxdem.state.State` of ONE
member and returns a :class:`ForceResult`. Particle pairs are evaluated once
each, on the half list ``state.pair_slots`` (pairs i < j of the neighbour rows,
see :mod:`jaxdem.neighbors`), through
:func:`~jaxdem.contact.law.pair_interaction_both`; the force goes to i and its
negative to j, and each particle gets its own torque, by one ``segment_sum`` per end.
Wall laws run on the slots [W, S] of each wall's list of nearby particles
(:mod:`jaxdem.wall_lists`) through :func:`~jaxdem.contact.law.pair_interaction`,
all walls in one evaluation. Both are vmapped here and nowhere else.

Why a half list with a scatter (measured on the 2-core development machine,
float32, CPU time of the pair forces alone, 2000-sphere pile of
``benchmarks/throughput.py`` / funnel N = 1946 after 3000 steps): the former
evaluation on the full rows [N, K] (both orders of every pair, summed per row
without a scatter) ran the laws on N*K = 14000 / 19460 slots for 2787 / 4039
pairs, 1.40 / 2.02 ms. On the half list sized on the mean occupancy (P = 3500 /
4865 slots), 0.66 / 0.87 ms. XLA CPU's scatter does not eat the gain: adding
the results to both ends by ``segment_sum`` was faster than a second gather
through a per-slot table (0.97 vs 1.09 ms / 0.80 vs 0.99 ms in a prototype),
and one scatter of both ends as fast as two (one of them sorted). The list is
built at each rebuild and stored: deriving it in every step from the rows
(a cumulative sum and a compaction) cost 0.6 ms per step, more than it saved;
a capacity of N*K/2 (no occupancy-based sizing) cost 25 % more; building the
list costs 0.27 ms per rebuild (of 7.2 ms). Whole step, alternating old and new
in one process, two sessions: pile 1.77 / 2.32 -> 0.78 / 0.96 ms, funnel
2.73 / 2.80 -> 1.23 / 1.31 ms (2.2-2.4x); float64 positions of a 300-particle
funnel after 2000 steps agree to 3e-17 m.

Session 24, measured on the same pile (alternating in one process, 8-10 chunks
of 400 steps each, median ms per step): the two ends summed by two
``segment_sum`` calls of [P, 7] instead of one of the stacked [2P, 7], and the
overlap ratio reduced to its largest value (the one thing the explosion check
needs) instead of scattered to every particle: 0.58 -> 0.47 ms. The stacked
array was one loop over 2P x 7 entries costing about as much as the laws'
largest loop.

The full-rows evaluation stays as :func:`particle_rows`: the reference that
the tests compare the half list with, and the path of the one law that needs
two histories per pair (EPSD with the contact-point lever).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbors, wall_lists
from .contact.geometry import ContactGeometry, ContactHistory, PairConstants, pair_constants
from .contact.law import cross, half_list_supported, pair_interaction, pair_interaction_both
from .effects import BodyContext, get_effect
from .safe_math import row_sum, safe_divide, safe_norm


class ForceResult(NamedTuple):
    force: jax.Array  # [N, 3] including gravity
    torque: jax.Array  # [N, 3]
    history: ContactHistory  # [P, 3] on the half list, [N, K, 3] on the full rows
    wall_histories: tuple  # ContactHistory [W, S, 3] per wall (its list of nearby particles)
    max_overlap_ratio: jax.Array  # [] largest overlap / smaller radius over all contacts (0: none)
    max_overlap_particle: jax.Array  # [] int32: a particle of that contact
    n_contacts: jax.Array  # [N] active pair contacts (for coordination numbers)
    wall_contact_histograms: tuple  # [K + 1] int32 per wall: particles with 0 ... K slots in range of it
    contact_slot_overflow: jax.Array  # [] bool: a particle had more slots in range of a wall than its K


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


def _pair_geometry(state, mass, inertia, a, b, valid):
    """Contact geometry of the pairs (a, b) (index arrays of any one shape), seen from a.

    The relative velocity's spin part is written symmetrically (each particle's own lever), so
    that the pair seen from b is the exact negative. Returns (geometry, overlap, r_a, r_b)."""
    dx = state.position[b] - state.position[a]
    dist = safe_norm(dx)
    normal = safe_divide(dx, dist[..., None])
    r_i, r_j = state.radius[a], state.radius[b]
    overlap = r_i + r_j - dist
    lever_i, lever_j = r_i - 0.5 * overlap, r_j - 0.5 * overlap
    w_i, w_j = state.angular_velocity[a], state.angular_velocity[b]
    spin = lever_i[..., None] * cross(w_i, normal) + lever_j[..., None] * cross(w_j, normal)
    rel_velocity = (state.velocity[a] - state.velocity[b]) + spin
    m_i, m_j = mass[a], mass[b]
    i_i, i_j = inertia[a], inertia[b]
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
        in_range=valid & state.active[a] & state.active[b] & (dist > 0),
    )
    return geometry, overlap, r_i, r_j


def particle_pairs(model, params, state, mass, inertia, pair_effects):
    """Pair forces, torques, new history [P, 3], the largest overlap ratio and a particle of its
    contact (see :func:`largest_overlap`), and contact counts [N].

    Each pair i < j of the half list ``state.pair_slots`` is evaluated once; its
    force is added to i and subtracted from j, its two torques added to each,
    by one ``segment_sum`` per end. The history is aligned with the half list (entry
    p belongs to the pair of slot ``pair_slots[p]``, seen from i), so a step
    reads and writes it without a gather or scatter."""
    if not half_list_supported(model.law):
        return particle_rows(model, params, state, mass, inertia, pair_effects)
    N = state.position.shape[0]
    i, j, valid = neighbors.pair_ids(state.nbrs.idx, state.pair_slots)
    geometry, overlap, r_i, r_j = _pair_geometry(state, mass, inertia, i, j, valid)
    constants = _gather_constants(_particle_table(params), state.type_id[i], state.type_id[j], params.n_types == 1)
    pair_fx = [(e.fn, p) for e, p in pair_effects]

    def one(g, l_j, c, h):
        return pair_interaction_both(model.law, g, l_j, c, h, model.dt, pair_fx)

    lever_j = r_j - 0.5 * overlap
    force, torque_i, torque_j, new_history, normal_result = jax.vmap(one)(geometry, lever_j, constants, state.history)
    active = normal_result.active
    # each end by its own scatter of [P, 7] (force, torque, contact count; padding goes to segment N,
    # dropped): stacking both ends into one [2P, 7] array first cost more than the second scatter
    count = active.astype(force.dtype)[:, None]
    fx, fy, fz, *torques_i, tjx, tjy, tjz, n = _law_columns(geometry.in_range, force, torque_i, torque_j, count)
    on_i = jnp.stack([fx, fy, fz, *torques_i, n], axis=1)
    on_j = jnp.stack([-fx, -fy, -fz, tjx, tjy, tjz, n], axis=1)
    total = jax.ops.segment_sum(on_i, jnp.where(valid, i, N), num_segments=N) + jax.ops.segment_sum(
        on_j, jnp.where(valid, j, N), num_segments=N
    )
    ratio, particle = largest_overlap(jnp.where(active, overlap / jnp.minimum(r_i, r_j), 0.0), i)
    # the same for the history: [P, 3] stacked from the columns computed once (10 % of the pair forces)
    new_history = jax.tree_util.tree_map(lambda h: jnp.stack(list(_law_columns(valid, h)), axis=1), new_history)
    return total[:, :3], total[:, 3:6], new_history, (ratio, particle), jnp.round(total[:, 6]).astype(jnp.int32)


def _law_columns(in_range, *outputs):
    """The laws' per-contact outputs ([M, c] each), zero out of range, as the rows of one [sum c, M]
    array that is computed once (``optimization_barrier``) before the scatters' operands are
    stacked from its rows.

    Why (session 26, the 6 s cross-check's final heap, P = 3892 pair slots, float32, 2-core
    machine): stacked as [M, 7] per end, XLA fused the laws' last ~40 operations into each
    scatter's operand, one loop per end in which every entry evaluates only its own column's
    expression, so the tail of the contact law ran 7 times per pair and end; those two loops and
    the walls' one took 1.26 of the step's 2.74 ms in a trace. Computed once, column-major (one
    vectorisable loop per output row), then stacked: the pair forces took 440-597 instead of
    608-901 us per call (10 alternating rounds in one process, bit-identical totals). Transposing
    the [sum c, M] array instead of stacking its rows cost a layout copy per end (145 us each).
    The pair history gets the same treatment. Whole step of that heap, the three assemblies in one
    process, 8 alternating rounds of 500 steps, median: 0.568 ms (as before), 0.402 (forces and
    torques computed once), 0.366 (and the history); the positions after 500 steps are identical."""
    columns = jnp.concatenate([x.T for x in outputs])
    return jax.lax.optimization_barrier(jnp.where(in_range[None, :], columns, 0.0))


def largest_overlap(ratio, particle):
    """(largest of ``ratio`` [M], ``particle`` [M] at it) as ([], [] int32); (0, 0) for M = 0.

    The overlap ratio (overlap over the smaller radius) only feeds the explosion check, which needs
    its largest value and a particle to name: reduced here instead of scattered to every particle
    (a scatter-max over both ends of every pair). No derivative flows through it."""
    ratio = jax.lax.stop_gradient(ratio.reshape(-1))
    if ratio.shape[0] == 0:
        return jnp.zeros((), ratio.dtype), jnp.zeros((), jnp.int32)
    k = jnp.argmax(ratio)
    return jnp.maximum(ratio[k], 0.0), particle.reshape(-1)[k].astype(jnp.int32)


def _particle_table(params) -> PairConstants:
    p = params.particles
    return pair_constants(
        p.shear_modulus[:, None], p.poisson[:, None], p.shear_modulus[None, :], p.poisson[None, :], params.pp
    )


def particle_rows(model, params, state, mass, inertia, pair_effects):
    """:func:`particle_pairs` on the full rows [N, K]: both orders of each pair,
    summed per row, the history stored in both slots with opposite signs. The
    reference for the half list, and the path of the one law it cannot serve
    (EPSD with the contact-point lever: two springs per pair)."""
    N = state.position.shape[0]
    idx = state.nbrs.idx
    j = jnp.minimum(idx, N - 1)
    rows = jnp.broadcast_to(jnp.arange(N)[:, None], idx.shape)
    geometry, overlap, r_i, r_j = _pair_geometry(state, mass, inertia, rows, j, idx < N)
    constants = _gather_constants(_particle_table(params), state.type_id[rows], state.type_id[j], params.n_types == 1)
    force, torque, history, normal_result = _interact(model, geometry, constants, state.history, pair_effects)
    ratio = jnp.where(normal_result.active, overlap / jnp.minimum(r_i, r_j), 0.0)
    return force, torque, history, largest_overlap(ratio, rows), row_sum(normal_result.active.astype(jnp.int32))


def listed_wall_geometry(model, state, wall, ws, aux):
    """The contact geometry of one wall with the particles of its list: ``(p, c, K, S)``.

    ``p`` [W]: the list's rows clipped to a particle index (empty rows read particle N - 1 and are
    masked by the caller); ``c``: ``wall.contacts`` of those particles; ``S``: the wall's slots per
    row; ``K``: the entries kept per row, from the width of its contact histogram. ``K < S`` is a
    mesh, of whose candidates only the first K in range are evaluated. Shared by
    :func:`wall_contacts` and the benchmark that times the geometry alone."""
    N = state.position.shape[0]
    p = jnp.minimum(ws.rows, N - 1)
    S = wall_lists.slots(wall, ws)
    K = ws.contact_histogram.shape[-1] - 1
    c = wall.contacts(
        state.position[p],
        state.radius[p],
        ws.offset,
        model.attraction_margin,
        aux,
        ws.candidates[p],
        **({"slots": K} if K < S else {}),
    )
    return p, c, K, S


def wall_contacts(model, params, state, mass, inertia, wall_aux, pair_effects):
    """All walls at once, on their lists of nearby particles (:mod:`jaxdem.wall_lists`).

    Each wall contributes K entries for each particle of its list ``rows`` [W]: all its S slots
    (K = S, an analytic wall), or the first K of its candidates in range of contact (a mesh, whose
    S candidate slots are mostly out of contact: :func:`jaxdem.walls.mesh.mesh_contacts`). The entries of all walls are
    concatenated so that the laws run as one fused computation, and their forces and torques reach
    the particles by one ``segment_sum``. Returns (force [N, 3], torque [N, 3], the new history
    [W, S, 3] of each wall, (largest overlap ratio, its particle) as :func:`largest_overlap`, the
    histogram [K + 1] of the entries in range per particle of each wall, True if a particle had
    more than K in range of a wall)."""
    N = state.position.shape[0]
    if not model.walls:
        zero = jnp.zeros_like(state.position)
        return (
            zero,
            zero,
            (),
            largest_overlap(jnp.zeros_like(state.radius[:0]), jnp.zeros(0, jnp.int32)),
            (),
            jnp.array(False),
        )
    pid, distance, normal, valid, velocity, material, layouts, histograms = [], [], [], [], [], [], [], []
    history = []
    overflow = jnp.array(False)
    for wall, ws, aux in zip(model.walls, state.walls, wall_aux, strict=True):
        p, c, K, S = listed_wall_geometry(model, state, wall, ws, aux)
        compact = K < S
        W = c.distance.shape[0]
        listed = (ws.rows < N) & (ws.enabled > 0.5)
        touching = c.valid & listed[:, None] & state.active[p][:, None]
        d, n, h = c.distance, c.normal, ws.history
        if c.in_range is None:  # an analytic wall: in range is valid
            count = jnp.sum(touching, axis=-1, dtype=jnp.int32)
        else:
            count = jnp.where(listed, c.in_range, 0)
        if compact:
            h = jax.tree_util.tree_map(lambda x, slot=c.slot: jnp.take_along_axis(x, slot[..., None], 1), h)
            layouts.append((W, K, c.slot, S))
        else:
            layouts.append((W, S, None, S))
        overflow = overflow | jnp.any(count > K)
        histograms.append(wall_lists.histogram(count, K))
        k = touching.shape[-1]
        pid.append(jnp.broadcast_to(p[:, None], (W, k)).reshape(-1))
        distance.append(d.reshape(-1))
        normal.append(-n.reshape(-1, 3))  # from the particle towards the wall
        valid.append(touching.reshape(-1))
        velocity.append(jnp.broadcast_to(ws.velocity, (W * k, 3)))
        material += [wall.material] * (W * k)
        history.append(h)
    pid, distance, normal, valid, velocity = (jnp.concatenate(x) for x in (pid, distance, normal, valid, velocity))
    history = jax.tree_util.tree_map(lambda *h: jnp.concatenate([x.reshape(-1, 3) for x in h]), *history)
    radius, m, inert = state.radius[pid], mass[pid], inertia[pid]
    w = state.angular_velocity[pid]
    overlap = radius - distance
    lever = radius - overlap
    geometry = ContactGeometry(
        overlap=overlap,
        normal=normal,
        rel_velocity=state.velocity[pid] + lever[:, None] * cross(w, normal) - velocity,
        rel_angular_velocity=w,
        radius_eff=radius,
        mass_eff=m,
        inertia_eff=inert,
        rolling_inertia=inert + m * lever**2,
        lever=lever,
        in_range=valid,
    )
    p, wp = params.particles, params.walls
    table = pair_constants(
        p.shear_modulus[:, None], p.poisson[:, None], wp.shear_modulus[None, :], wp.poisson[None, :], params.pw
    )
    single = params.n_types == 1 and params.n_wall_materials == 1
    constants = _gather_constants(table, state.type_id[pid], jnp.asarray(material, jnp.int32), single)
    pair_fx = [(e.fn, q) for e, q in pair_effects]

    def one(g, c, h):
        return pair_interaction(model.law, g, c, h, model.dt, pair_fx)

    f, t, h, normal_result = jax.vmap(one)(geometry, constants, history)
    total = jax.ops.segment_sum(jnp.stack(list(_law_columns(geometry.in_range, f, t)), axis=1), pid, num_segments=N)
    ratio = largest_overlap(jnp.where(normal_result.active & geometry.in_range, overlap / radius, 0.0), pid)
    sizes = [W * k for W, k, _, _ in layouts]
    parts = [jnp.split(x, list(np.cumsum(sizes)[:-1])) for x in h]
    in_range = jnp.split(geometry.in_range, list(np.cumsum(sizes)[:-1]))
    histories = []
    for pieces, used, (W, k, slot, S) in zip(zip(*parts, strict=True), in_range, layouts, strict=True):
        pieces = [piece.reshape(W, k, 3) for piece in pieces]
        if slot is not None:  # back onto the S slots: zero where not in contact, as the laws leave it
            pieces = [wall_lists.expand(piece, slot, used.reshape(W, k), S) for piece in pieces]
        histories.append(ContactHistory(*pieces))
    return total[:, :3], total[:, 3:], tuple(histories), ratio, tuple(histograms), overflow


def _column(interaction, material: int):
    return jax.tree_util.tree_map(lambda x: x[:, material], interaction)


def compute(model, params, state, wall_aux) -> ForceResult:
    mass, inertia = masses(params, state)
    pair_effects = _pair_effects(model, params, "pair")
    f_p, t_p, history, ratio_p, n_contacts = particle_pairs(model, params, state, mass, inertia, pair_effects)
    f_w, t_w, wall_histories, ratio_w, histograms, slot_overflow = wall_contacts(
        model, params, state, mass, inertia, wall_aux, pair_effects
    )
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
        max_overlap_ratio=jnp.maximum(ratio_p[0], ratio_w[0]),
        max_overlap_particle=jnp.where(ratio_w[0] > ratio_p[0], ratio_w[1], ratio_p[1]),
        n_contacts=n_contacts,
        wall_contact_histograms=histograms,
        contact_slot_overflow=slot_overflow,
    )
