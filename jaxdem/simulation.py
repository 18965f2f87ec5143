"""Set-up, step, rollout and run of a (batched) simulation.

Contract:

* :class:`Simulation` binds a static :class:`~jaxdem.model.Model` to a particle
  set (N radii and types, which fix the neighbour cutoff). All its functions
  work on a *batch*: every State/Params leaf has a leading axis B (B = 1 for a
  single run); the same compiled step serves every B.
* ``step(params, state)``: one rebuild decision for the whole batch, then each
  member advances by one semi-implicit Euler step::

      v <- v + dt F(x, v, ω)/m,   ω <- ω + dt τ/I,   x <- x + dt v

  (symplectic Euler: one force evaluation per step, velocity-dependent damping
  evaluated at the current velocity, as in EDEM/LIGGGHTS-class codes).
* ``run(params, state, n_steps)``: host loop over jitted chunks with error checks,
  neighbour-list overflow recovery (reallocate, rerun the chunk) and a progress
  callback. Errors raise :class:`~jaxdem.errors.SimulationError` naming the
  step, particle, batch member and cause.
* ``rollout(params, state, n_steps, segment)``: a pure, differentiable function
  (reverse mode through ``jax.checkpoint`` on segments of steps; forward mode
  works too). No reallocation inside: call ``prepare_for_gradient`` first.
* Several devices (:mod:`jaxdem.distributed`): ``run`` pads the batch to a
  multiple of the device count, shards it over the batch axis (each device
  steps its members with ``jax.shard_map``; one scalar all-reduce per step
  keeps the batch-wide rebuild decision), and returns the real members;
  ``rollout`` shards over this process's devices. The discrete state
  (neighbour lists, removals, rebuild steps, errors) is that of the
  single-device run of the same batch; floating-point values agree up to the
  last bits (XLA fuses a multi-device program differently, e.g. into other
  FMAs). One device: the code path and results of a single-device run.
  ``init`` builds the state unsharded, on the host's default device.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import distributed, interrupts, neighbors, rungs, shared_programs, wall_lists
from . import forces as forces_mod
from .contact.geometry import ContactHistory
from .contact.jkr import attraction_reach
from .contact.law import half_list_supported
from .errors import LIST_OVERFLOW, ErrorCode, ParameterError, SimulationError, describe, union_code
from .model import Model
from .params import Params, batch_size, broadcast_batch, validate
from .state import State, WallState  # noqa: F401  (WallState: built in init)
from .timestep import check_time_step

# ``tighten_pair_list``: the half list is cut back when it holds at least this many times the slots
# its pairs need (capacity multiplier x the count, as at init) ...
TIGHTEN_SLACK = 1.5
# ... and the slots saved over the steps left (x members) are worth a recompile of the step loop:
# ~100 ns per pair slot and step on a 2-core CPU, a few seconds per compile
TIGHTEN_MIN_SLOT_STEPS = 1e8


def _tree_where(pred, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def _batch_fingerprint(params, state):
    return np.concatenate([distributed.fingerprint(params), distributed.fingerprint(state.position)])


@functools.partial(jax.jit, static_argnums=0)
def _largest_displacement(spec, position, nbrs, active):
    """[B] the largest displacement of an active particle since the last rebuild, per member."""
    return jax.vmap(lambda x, n, a: neighbors.displacement_spread(spec, x, n, a)[0])(position, nbrs, active)


@jax.jit
def _list_use(pair_slots, empty, active):
    """Per member: half-list slots in use, active particles."""
    return jnp.sum(pair_slots < empty, axis=-1), jnp.sum(active, axis=-1)


class Simulation:
    def __init__(self, model: Model, radius, type_id, n_types: int | None = None, devices: int | None = None):
        """``devices``: how many devices a batch is sharded over (default: :func:`jaxdem.distributed.configure`,
        else all present; 1 switches sharding off)."""
        radius = np.asarray(radius, float)
        type_id = np.asarray(type_id, np.int32)
        if radius.ndim != 1 or type_id.shape != radius.shape:
            raise ParameterError(f"radius and type_id must be [N] arrays, got {radius.shape} and {type_id.shape}")
        if not np.all(np.isfinite(radius)) or np.any(radius <= 0):
            bad = int(np.argmax(~np.isfinite(radius) | (radius <= 0)))
            raise ParameterError(f"particle {bad} has a non-positive radius {radius[bad]}")
        if np.any(type_id < 0):
            raise ParameterError("particle type ids must be >= 0")
        self.model = model
        self.n_particles = int(radius.shape[0])
        self.n_types = int(n_types if n_types is not None else type_id.max() + 1)
        if type_id.max() >= self.n_types:
            raise ParameterError(f"type id {type_id.max()} >= number of types {self.n_types}")
        self.radius = radius
        self.type_id = type_id
        self.dtype = jnp.dtype(model.dtype)
        # where the pair history lives: [P] aligned with the half list, or [N, K] on the full rows
        self.pair_history = half_list_supported(model.law)
        self.max_radius = float(radius.max())
        # the lists' cutoff and skin are constants of every compiled program: sized on the largest radius
        # rounded up to a rung (at most 1.1 % more), other fills of the same size distribution share them
        self.list_radius = rungs.length_up(self.max_radius)
        self.skin = float(model.skin if model.skin is not None else 0.3 * self.list_radius)
        # the half list keeps the pairs whose gap is below this (neighbors.pair_slots)
        self.pair_reach = self.skin + float(model.attraction_margin)
        cutoff = 2.0 * self.list_radius + model.attraction_margin
        self.parking = self._parking_positions(cutoff + self.skin)
        lower = np.minimum(np.asarray(model.domain_lower), self.parking.min(0)) - cutoff
        upper = np.asarray(model.domain_upper) + cutoff
        self.spec = neighbors.NeighborSpec(
            cutoff=cutoff,
            skin=self.skin,
            box_lower=tuple(lower.tolist()),
            box_size=tuple((upper - lower).tolist()),
            cell_list=True if model.cell_list is None else model.cell_list,
            capacity_multiplier=model.capacity_multiplier,
        )
        if model.cell_list is None:
            self.spec = dataclasses.replace(
                self.spec, cell_list=not neighbors.all_pairs_is_cheaper(self.spec, self.n_particles)
            )
        try:
            neighbors.check_cell_count(self.spec)
        except ValueError as e:
            raise ParameterError(str(e)) from None
        self._nbr_fns = neighbors.make_neighbor_fns(self.spec)
        # a mesh's candidate search reaches radius + skin + attraction margin (``_rebuild``): its face grid
        # is sized on the largest particle
        search = self.list_radius + self.skin + float(model.attraction_margin)
        self.wall_aux = tuple(
            (w.device_arrays(self.dtype, search) if wall_lists.is_mesh(w) else w.device_arrays(self.dtype))
            if hasattr(w, "device_arrays")
            else None
            for w in model.walls
        )
        self.batch_mode = model.batch_mode or ("map" if jax.default_backend() == "cpu" else "vmap")
        if self.batch_mode not in ("map", "unroll", "vmap"):
            raise ParameterError(f"batch_mode must be 'map', 'unroll' or 'vmap', got '{self.batch_mode}'")
        if devices is not None:
            distributed._check_device_count(devices)
        self.devices = devices
        # a Simulation of the same static scene built earlier in this process lends its compiled programs
        # (and its neighbour functions, which the lists' pytrees carry): see jaxdem.shared_programs
        programs = shared_programs.REGISTRY.get_or_add(self._static_key(), self._own_programs)
        self._nbr_fns = programs.owner._nbr_fns
        self._jit_step = programs.jit_step
        self._jit_chunk = programs.jit_chunk
        self._jit_rebuild = programs.jit_rebuild
        self._sharded_chunks = programs.sharded_chunks  # mesh -> jitted shard_map of _chunk
        self._tightened_rebuilds = programs.tightened_rebuilds  # half-list capacity -> jitted rebuild at it
        self._wall_count_fns = programs.wall_count_fns  # wall index -> jitted count of the particles near it

    # everything the traced code reads from ``self`` (shared_programs: two Simulations whose values agree
    # run the same programs); radius, type_id and max_radius are read by host-side checks only
    _static_fields = (
        "model",
        "n_particles",
        "n_types",
        "dtype",
        "pair_history",
        "list_radius",
        "skin",
        "pair_reach",
        "parking",
        "spec",
        "wall_aux",
        "batch_mode",
        "devices",
    )

    def _static_key(self):
        from .effects import get_effect

        effects = tuple(get_effect(name) for name in self.model.effects)  # a plug-in by identity
        return (
            (type(self),)
            + tuple((name, shared_programs.static_key(getattr(self, name))) for name in self._static_fields)
            + (shared_programs.static_key(effects),)
        )

    def _own_programs(self) -> shared_programs.Programs:
        return shared_programs.Programs(
            owner=self,
            jit_step=jax.jit(self.step),
            jit_chunk=jax.jit(self._chunk),
            jit_rebuild=jax.jit(jax.vmap(self._rebuild)),
        )

    # ------------------------------------------------------------------ set-up
    def _parking_positions(self, spacing: float) -> np.ndarray:
        """Spots below the domain, one per particle, farther apart than the cutoff."""
        lo, hi = np.asarray(self.model.domain_lower), np.asarray(self.model.domain_upper)
        per_side = max(1, int((hi[0] - lo[0]) // spacing))
        n = self.n_particles
        k = np.arange(n)
        x = lo[0] + spacing * (0.5 + k % per_side)
        y = lo[1] + spacing * (0.5 + (k // per_side) % per_side)
        z = lo[2] - spacing * (1.5 + k // per_side**2)
        return np.stack([x, y, z], axis=1)

    def init(
        self,
        params: Params,
        position,
        velocity=None,
        angular_velocity=None,
        batch: int | None = None,
        overlap_tolerance: float = 0.05,
    ) -> State:
        """Initial batched state. ``position`` is [N,3] (shared) or [B,N,3]."""
        position = np.asarray(position, float)
        B = batch or (position.shape[0] if position.ndim == 3 else batch_size(params) or 1)
        if position.ndim == 2:
            position = np.broadcast_to(position, (B,) + position.shape)
        if position.shape != (B, self.n_particles, 3):
            raise ParameterError(f"positions must be [{self.n_particles}, 3] or [B, N, 3], got {position.shape}")
        if not np.all(np.isfinite(position)):
            raise ParameterError("initial positions contain NaN or inf")
        lo, hi = np.asarray(self.model.domain_lower), np.asarray(self.model.domain_upper)
        outside = np.any((position < lo) | (position > hi), axis=-1)
        if np.any(outside):
            b, i = np.argwhere(outside)[0]
            raise ParameterError(f"particle {i} (member {b}) starts outside the domain at {position[b, i].tolist()}")
        zeros = np.zeros_like(position)
        velocity = zeros if velocity is None else np.broadcast_to(np.asarray(velocity, float), position.shape)
        angular_velocity = (
            zeros if angular_velocity is None else np.broadcast_to(np.asarray(angular_velocity, float), position.shape)
        )
        dt = self.dtype
        nbrs = self.allocate_neighbors(jnp.asarray(position, dt))
        self._check_initial_overlaps(position, nbrs, overlap_tolerance)
        K = nbrs.idx.shape[-1]
        N = self.n_particles
        P = neighbors.pair_capacity(
            nbrs.idx, self.spec.capacity_multiplier, position=position, radius=self.radius, reach=self.pair_reach
        )
        walls = []
        for wall in self.model.walls:
            S = wall.n_slots
            M = S if wall_lists.is_mesh(wall) else 0
            rows, wall_history = wall_lists.empty(B, wall_lists.floor_capacity(N), N, S, dt)
            walls.append(
                WallState(
                    enabled=jnp.ones((B,), dt),
                    offset=jnp.zeros((B, 3), dt),
                    velocity=jnp.zeros((B, 3), dt),
                    offset_at_build=jnp.zeros((B, 3), dt),
                    history=wall_history,
                    candidates=jnp.full((B, N, M), getattr(wall, "n_faces", 0), jnp.int32),
                    rows=rows,
                    contact_histogram=jnp.zeros((B, wall_lists.initial_contact_slots(wall) + 1), jnp.int32),
                )
            )
        state = State(
            position=jnp.asarray(position, dt),
            velocity=jnp.asarray(velocity, dt),
            angular_velocity=jnp.asarray(angular_velocity, dt),
            radius=jnp.broadcast_to(jnp.asarray(self.radius, dt), (B, N)),
            type_id=jnp.broadcast_to(jnp.asarray(self.type_id), (B, N)),
            active=jnp.ones((B, N), bool),
            nbrs=nbrs,
            history=ContactHistory.zeros((B, P) if self.pair_history else (B, N, K), dt),
            pair_slots=jnp.full((B, P), N * K, jnp.int32),  # filled by the rebuild below
            walls=tuple(walls),
            step=jnp.zeros((B,), jnp.int32),
            error=jnp.zeros((B,), jnp.int32),
            error_step=jnp.full((B,), -1, jnp.int32),
            error_particle=jnp.full((B,), -1, jnp.int32),
            n_rebuilds=jnp.zeros((B,), jnp.int32),
            lists_stale=jnp.zeros((B,), bool),
        )
        state = self._jit_rebuild(state)  # chooses mesh candidates, keeps the fresh list
        for _ in range(8):  # a member with more crowded cells than the sampled ones: grow the list
            overflow = union_code(state.error) & LIST_OVERFLOW
            if not overflow:
                break
            state = self._jit_rebuild(self.reallocate(state, overflow=overflow))
        self.check(state)
        return state

    def allocate_neighbors(self, position):
        """Neighbour lists for ``position`` [B, N, 3] (host side): rows for a dense packing of the
        smallest spheres, cells no deeper than such a packing needs (``neighbors.allocate_batch``),
        so that a run that starts loose (a fill, a resumed checkpoint) does not overflow and
        recompile as its particles pack."""
        r_min = rungs.length_down(float(self.radius.min()))  # on a rung: K and the cells' depth follow it
        return neighbors.allocate_batch(
            self._nbr_fns,
            self.spec,
            position,
            min_capacity=neighbors.dense_packing_capacity(self.spec, r_min, self.n_particles),
            min_radius=r_min,
        )

    def _check_initial_overlaps(self, position, nbrs, tolerance):
        idx = np.asarray(nbrs.idx)
        N = self.n_particles
        for b in range(position.shape[0]):
            j = np.minimum(idx[b], N - 1)
            d = np.linalg.norm(position[b][j] - position[b][:, None, :], axis=-1)
            r = self.radius
            overlap = (r[:, None] + r[j] - d) / np.minimum(r[:, None], r[j])
            overlap = np.where(idx[b] < N, overlap, -np.inf)
            if overlap.size and overlap.max() > tolerance:
                i, k = np.unravel_index(np.argmax(overlap), overlap.shape)
                raise ParameterError(
                    f"particles {i} and {idx[b][i, k]} (member {b}) overlap by {overlap[i, k]:.1%} of the smaller "
                    f"radius at the start (tolerance {tolerance:.0%})"
                )

    def check_params(self, params: Params) -> Params:
        """Validate a parameter batch against this simulation; returns it in the run dtype."""
        validate(params)
        if params.n_types != self.n_types:
            raise ParameterError(
                f"parameters describe {params.n_types} particle types, the particles use {self.n_types}"
            )
        n_mat = params.n_wall_materials
        for wall in self.model.walls:
            if wall.material >= n_mat:
                raise ParameterError(f"wall '{wall.name}' uses material {wall.material}, parameters have {n_mat}")
        check_time_step(self.model.dt, params, self.radius, self.type_id)
        for name in params.effects:
            if name not in self.model.effects:
                raise ParameterError(
                    f"parameters name effect '{name}' which the model does not enable {self.model.effects}"
                )
        self._check_attraction_range(params)
        return params.astype(self.dtype)

    def _check_attraction_range(self, params):
        """What acts across a gap -- the JKR attraction (with the JKR law) and a pair effect that declares its
        reach -- must lie within the neighbour lists' reach beyond contact: pairs farther apart drop out."""
        from .effects import effect_reach

        reaches = {"a pair effect": effect_reach(params.effects)}
        if self.model.law.normal == "jkr":
            reaches["JKR attraction"] = attraction_reach(params, self.max_radius)
        what, reach = max(reaches.items(), key=lambda item: item[1])
        if reach > self.model.attraction_margin * (1 + 1e-6):
            of = f" ({sorted(params.effects)})" if what == "a pair effect" else ""
            raise ParameterError(
                f"{what} reaches {reach:.3e} m beyond contact{of}, more than the model's attraction_margin "
                f"{self.model.attraction_margin:.3e} m: pairs beyond it would drop out of the neighbour list; "
                f"raise Model.attraction_margin (e.g. to {1.2 * reach:.2e})"
            )

    # ------------------------------------------------------------- one member
    def _needs_rebuild(self, state: State):
        """Whether a list may miss a pair or a wall contact by the next step. The lists hold every
        pair (particle and wall) whose gap was below skin + attraction margin at the build, so they
        stay valid while no gap can have closed by more than the skin: between two particles by
        ``|Δ_i - Δ_j| <= 2 spread`` (:func:`neighbors.displacement_spread`), between a particle and a
        wall by ``|Δ_i| + |Δ_wall|``.
        The bound on pairs ignores motion they share, so a stream falling from the funnel rebuilds
        1.6-1.7x less often than with ``2 max |Δ_i|`` (measured on the cross-check's discharge,
        docs/liggghts_crosscheck.md, session 30)."""
        largest, spread = neighbors.displacement_spread(self.spec, state.position, state.nbrs, state.active)
        need = (2.0 * spread > self.skin) | state.lists_stale
        if state.walls:  # without walls, motion shared by every particle needs no rebuild at all
            wall = jnp.max(jnp.stack([jnp.sqrt(jnp.sum((ws.offset - ws.offset_at_build) ** 2)) for ws in state.walls]))
            need = need | (largest + wall > self.skin)
        return need

    def _carry_history(self, old_idx, old_slots, new_idx, new_slots, history):
        """The pair history of one member moved from the old lists to the new ones (by particle ids)."""
        if self.pair_history:
            return jax.tree_util.tree_map(
                lambda h: neighbors.remap_pairs(old_idx, old_slots, new_idx, new_slots, h), history
            )
        N = self.n_particles
        return jax.tree_util.tree_map(lambda h: neighbors.remap_slots(old_idx, new_idx, h, N), history)

    def _rebuild(self, state: State, pair_capacity: int | None = None) -> State:
        """Fresh lists for the current positions; ``pair_capacity`` (static): another size for the
        half list (default: its present one)."""
        nbrs = neighbors.update_rows(self.spec, state.nbrs, neighbors.to_box(self.spec, state.position))
        P = state.pair_slots.shape[-1] if pair_capacity is None else pair_capacity
        pair_slots, pairs_over = neighbors.pair_slots(nbrs.idx, P, state.position, state.radius, self.pair_reach)
        history = self._carry_history(state.nbrs.idx, state.pair_slots, nbrs.idx, pair_slots, state.history)
        error = jnp.where(neighbors.overflowed(nbrs), ErrorCode.NEIGHBOR_OVERFLOW, 0) | jnp.where(
            pairs_over, ErrorCode.PAIR_OVERFLOW, 0
        )
        walls = []
        reach = self.skin + self.model.attraction_margin
        pos = jax.lax.stop_gradient(state.position)
        for wall, ws, aux in zip(self.model.walls, state.walls, self.wall_aux, strict=True):
            cand = ws.candidates
            if wall_lists.is_mesh(wall):  # as many candidates as the state's slots (they grow on overflow)
                cand, over = wall.candidates(pos, state.radius, ws.offset, reach, aux, wall_lists.slots(wall, ws))
                error = error | jnp.where(over, ErrorCode.WALL_OVERFLOW, 0)
            rows, hist, over = wall_lists.rebuild(wall, ws, aux, pos, state.radius, reach, cand, ws.rows.shape[0])
            error = error | jnp.where(over, ErrorCode.WALL_LIST_OVERFLOW, 0)
            walls.append(ws.replace(rows=rows, history=hist, candidates=cand, offset_at_build=ws.offset))
        state = self._record_error(state, error.astype(jnp.int32), jnp.int32(-1))
        return state.replace(
            nbrs=nbrs,
            history=history,
            pair_slots=pair_slots,
            walls=tuple(walls),
            n_rebuilds=state.n_rebuilds + 1,
            lists_stale=jnp.zeros_like(state.lists_stale),
        )

    def _record_error(self, state, bits, particle):
        first = (state.error == 0) & (bits != 0)
        return state.replace(
            error=state.error | bits,
            error_step=jnp.where(first, state.step, state.error_step),
            error_particle=jnp.where(first, particle, state.error_particle),
        )

    def _advance(self, params: Params, state: State) -> State:
        model, dt = self.model, self.model.dt
        result = forces_mod.compute(model, params, state, self.wall_aux)
        mass, inertia = forces_mod.masses(params, state)
        velocity = state.velocity + dt * result.force / mass[:, None]
        angular_velocity = state.angular_velocity + dt * result.torque / inertia[:, None]
        position = state.position + dt * velocity
        # remove particles that left the domain or fell below the removal height
        lo = jnp.asarray(model.domain_lower, position.dtype)
        hi = jnp.asarray(model.domain_upper, position.dtype)
        leaving = jnp.any((position < lo) | (position > hi), axis=-1)
        if model.remove_below_z is not None:
            leaving = leaving | (position[:, 2] < model.remove_below_z)
        finite = jnp.all(jnp.isfinite(position) & jnp.isfinite(velocity) & jnp.isfinite(angular_velocity), axis=-1)
        active = state.active & ~(leaving & finite)
        keep = active[:, None]
        parking = jnp.asarray(self.parking, position.dtype)
        position = jnp.where(keep, position, parking)
        velocity = jnp.where(keep, velocity, 0.0)
        angular_velocity = jnp.where(keep, angular_velocity, 0.0)
        walls = tuple(
            ws.replace(offset=ws.offset + dt * ws.velocity, history=h, contact_histogram=c)
            for ws, h, c in zip(state.walls, result.wall_histories, result.wall_contact_histograms, strict=True)
        )
        # errors: NaN first (it also poisons the overlap test), then blown-up overlaps
        bad = state.active & ~finite
        exploded = result.max_overlap_ratio > model.max_overlap_fraction  # contacts of active particles only
        # a step longer than a fraction of the radius can tunnel through a contact unseen
        stride = jnp.where(active, dt * jnp.sqrt(jnp.sum(velocity**2, -1)) / state.radius, 0.0)
        too_fast = stride > model.max_overlap_fraction
        bits = (
            jnp.where(jnp.any(bad), ErrorCode.NAN, 0)
            | jnp.where(exploded, ErrorCode.OVERLAP, 0)
            | jnp.where(jnp.any(too_fast), ErrorCode.TOO_FAST, 0)
            | jnp.where(result.contact_slot_overflow, ErrorCode.CONTACT_SLOT_OVERFLOW, 0)
        )
        particle = jnp.where(
            jnp.any(bad), jnp.argmax(bad), jnp.where(exploded, result.max_overlap_particle, jnp.argmax(stride))
        )
        state = self._record_error(state, bits.astype(jnp.int32), particle.astype(jnp.int32))
        return state.replace(
            position=position,
            velocity=velocity,
            angular_velocity=angular_velocity,
            active=active,
            history=result.history,
            walls=walls,
            step=state.step + 1,
        )

    # ------------------------------------------------------------------ batch
    def step(self, params: Params, state: State) -> State:
        """One step of every member (params and state carry a leading batch axis)."""
        return self._step(params, state)

    def _step(self, params: Params, state: State, axis_name: str | None = None) -> State:
        """``step``; inside ``shard_map`` (``axis_name`` set) the rebuild decision spans all shards."""
        state = jax.lax.cond(
            self._batch_needs_rebuild(state, axis_name), self._over_batch(self._rebuild), lambda s: s, state
        )
        return self._over_batch(self._advance)(params, state)

    def _batch_needs_rebuild(self, state: State, axis_name: str | None = None):
        """One rebuild decision for the whole batch (and, inside ``shard_map``, for all shards)."""
        need = jnp.any(jax.vmap(self._needs_rebuild)(state))
        if axis_name is not None:
            need = jax.lax.psum(need.astype(jnp.int32), axis_name) > 0
        return need

    def _over_batch(self, fn):
        """Apply a one-member function to every member: ``vmap`` (one wide
        computation, best on GPU), ``lax.map`` (members one after another,
        best on CPU, where a member's arrays fit the cache: measured 1.6x more
        particle-steps/s at B = 8 than ``vmap``) or the same one after another
        unrolled (``"unroll"``: no inner loop, whose carried batch costs ~1.25-1.45x
        at B = 3 on the mixture's funnel, measured; compile time grows about
        linearly with B, 7 -> 13 s at B = 3). Same results up to round-off."""
        if self.batch_mode == "vmap":
            return jax.vmap(fn)
        if self.batch_mode == "unroll":

            def unrolled(*args):
                n = jax.tree_util.tree_leaves(args)[0].shape[0]
                outs = [fn(*jax.tree_util.tree_map(lambda x, b=b: x[b], args)) for b in range(n)]
                return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *outs)

            return unrolled
        return lambda *args: jax.lax.map(lambda a: fn(*a), args)

    def _chunk(self, params, state, n_steps, axis_name=None):
        """``n_steps`` (traced) of :meth:`_step`, as two nested loops: the outer one rebuilds where
        needed, the inner one advances until the next rebuild is due. The same steps and rebuilds
        as a loop over :meth:`_step`, but the conditional runs once per rebuild instead of once per
        step: XLA's CPU conditional copies the whole state into its result even when it does not
        rebuild (measured 24 us of a 0.45 ms step on the 2000-sphere pile)."""
        advance = self._over_batch(self._advance)
        rebuild = self._over_batch(self._rebuild)

        def advancing(carry):  # at least one step after each (possible) rebuild, as _step takes
            i, first, s = carry
            return (i < n_steps) & (first | ~self._batch_needs_rebuild(s, axis_name))

        def advance_one(carry):
            i, _, s = carry
            return i + 1, jnp.array(False), advance(params, s)

        def rebuild_then_advance(carry):
            i, s = carry
            s = jax.lax.cond(self._batch_needs_rebuild(s, axis_name), rebuild, lambda s: s, s)
            i, _, s = jax.lax.while_loop(advancing, advance_one, (i, jnp.array(True), s))
            return i, s

        start = jnp.zeros((), jnp.asarray(n_steps).dtype)
        _, state = jax.lax.while_loop(lambda c: c[0] < n_steps, rebuild_then_advance, (start, state))
        return state

    def _sharded_chunk(self, mesh):
        """``_chunk`` with the batch split over ``mesh``: each device runs its members."""
        key = tuple(d.id for d in mesh.devices.flat)
        if key not in self._sharded_chunks:
            spec = jax.sharding.PartitionSpec(distributed.AXIS)
            fn = jax.shard_map(
                lambda p, s, n: self._chunk(p, s, n, distributed.AXIS),
                mesh=mesh,
                in_specs=(spec, spec, jax.sharding.PartitionSpec()),
                out_specs=spec,
                check_vma=False,
            )
            self._sharded_chunks[key] = jax.jit(fn)
        return self._sharded_chunks[key]

    def _mesh(self, batch: int, local_only: bool = False):
        return distributed.mesh_for_batch(batch, self.devices, local_only=local_only)

    def rollout(self, params: Params, state: State, n_steps: int, segment: int | None = None) -> State:
        """Differentiable rollout of ``n_steps`` (static) steps.

        Reverse mode stores one state per segment and recomputes inside it
        (``jax.checkpoint`` on segments and on steps); memory grows like
        n_steps/segment + segment states plus one step's intermediates. The
        default segment is about sqrt(n_steps).
        """
        segment = segment or max(1, int(round(math.sqrt(n_steps))))
        mesh = self._mesh(state.position.shape[0], local_only=True)
        if mesh is not None:  # pad, split the batch over this process's devices, drop the padding
            spec = jax.sharding.PartitionSpec(distributed.AXIS)
            (params, state), B = distributed.pad_batch((params, state), mesh.devices.size)
            fn = jax.shard_map(
                lambda p, s: self._rollout(p, s, n_steps, segment, distributed.AXIS),
                mesh=mesh,
                in_specs=(spec, spec),
                out_specs=spec,
                check_vma=False,
            )
            return distributed.unpad_batch(fn(params, state), B)
        return self._rollout(params, state, n_steps, segment)

    def _rollout(self, params, state, n_steps, segment, axis_name=None):
        n_seg, rest = divmod(n_steps, segment)

        # two levels: states at segment starts are stored; inside a segment each step is
        # checkpointed too, so the backward pass keeps one step's intermediates at a time
        step = jax.checkpoint(lambda p, s: self._step(p, s, axis_name))

        def run_segment(s, length):
            def body(carry, _):
                return step(params, carry), None

            return jax.lax.scan(body, s, None, length=length)[0]

        seg_fn = jax.checkpoint(lambda s: run_segment(s, segment))
        state = jax.lax.scan(lambda s, _: (seg_fn(s), None), state, None, length=n_seg)[0]
        if rest:
            state = run_segment(state, rest)
        return state

    # --------------------------------------------------------------- host side
    def reallocate(
        self, state: State, grow: float = 1.5, overflow: int = LIST_OVERFLOW, seen: State | None = None
    ) -> State:
        """Larger lists for the current positions, history carried over.

        ``overflow``: the :data:`~jaxdem.errors.LIST_OVERFLOW` bits that asked for it; only
        the list that overflowed grows (rows: ``NEIGHBOR_OVERFLOW``, half list:
        ``PAIR_OVERFLOW``, wall lists: ``WALL_LIST_OVERFLOW``, a mesh's candidate triangles per
        particle: ``WALL_OVERFLOW``, its contact slots: ``CONTACT_SLOT_OVERFLOW``): growing the rows for a
        half-list overflow made K grow 1.5x per overflow, and the per-rebuild cost with it.
        ``seen``: the state in which the overflow was seen (the end of the failed chunk);
        the half list and the wall lists are then sized on its counts (x the capacity
        multiplier) rather than grown by ``grow``, which over-allocated by up to 50 %."""
        old_idx, old_slots = state.nbrs.idx, state.pair_slots
        nbrs = state.nbrs
        if overflow & ErrorCode.NEIGHBOR_OVERFLOW:
            # jax-md sizes a new list as occupancy(now) * multiplier + extra; with extra = grow * K_old the new
            # capacity is at least grow x the old one even when the chunk's start is sparser than where it
            # overflowed (a stream landing on the heap): repeated reallocations then always converge
            extra = int(math.ceil(old_idx.shape[-1] * grow)) + 1
            nbrs = neighbors.allocate_batch(self._nbr_fns, self.spec, state.position, extra_capacity=extra)
        old_p = old_slots.shape[-1]
        minimum = old_p
        if overflow & ErrorCode.PAIR_OVERFLOW:
            minimum = int(math.ceil(old_p * grow)) + 1
            if seen is not None and not overflow & ErrorCode.NEIGHBOR_OVERFLOW:  # its rows hold every pair
                need = neighbors.pair_capacity(
                    seen.nbrs.idx, self.spec.capacity_multiplier, 0, seen.position, seen.radius, self.pair_reach
                )
                minimum = max(int(math.ceil(1.1 * old_p)) + 1, need)  # grows even if the count fell again
        P = neighbors.pair_capacity(
            nbrs.idx, self.spec.capacity_multiplier, minimum, state.position, state.radius, self.pair_reach
        )
        pair_slots = jax.vmap(lambda idx, x, r: neighbors.pair_slots(idx, P, x, r, self.pair_reach)[0])(
            nbrs.idx, state.position, state.radius
        )
        history = jax.vmap(self._carry_history)(old_idx, old_slots, nbrs.idx, pair_slots, state.history)
        walls = state.walls
        if overflow & ErrorCode.WALL_LIST_OVERFLOW:
            walls = self._grow_wall_lists(state, grow, seen)
        if overflow & ErrorCode.WALL_OVERFLOW:  # which mesh overflowed is not recorded: every mesh's M doubles
            walls = tuple(
                wall_lists.widen(wall, ws, wall_lists.grown_candidate_slots(wall, wall_lists.slots(wall, ws)))
                if wall_lists.is_mesh(wall)
                else ws
                for wall, ws in zip(self.model.walls, walls, strict=True)
            )
        if overflow & ErrorCode.CONTACT_SLOT_OVERFLOW:  # every wall evaluating fewer than its S slots grows
            walls = tuple(self._grow_contact_slots(wall, ws) for wall, ws in zip(self.model.walls, walls, strict=True))
        # the overflow that asked for this reallocation is resolved by it
        error = state.error & ~jnp.int32(overflow)
        clean = error == 0
        return state.replace(
            nbrs=nbrs,
            history=history,
            pair_slots=pair_slots,
            walls=walls,
            error=error,
            error_step=jnp.where(clean, -1, state.error_step),
            error_particle=jnp.where(clean, -1, state.error_particle),
            # the rows (if reallocated) and the half list were just built here, the wall lists at the last
            # rebuild: the rebuild criterion bounds the motion since one reference (a particle may move a full
            # skin before the next rebuild, _needs_rebuild), so the next step rebuilds every list at the new
            # sizes (inside the chunk's program: no program of its own to compile)
            lists_stale=jnp.ones_like(state.lists_stale),
        )

    def tighten_pair_list(self, state: State, steps_left: int) -> State:
        """``state`` with a smaller half list where it pays, else ``state`` itself (host side).

        The half list is sized on the pairs present at the start (a funnel fill: every particle
        packed) and never shrinks on its own, but the step's pair laws run on all of its slots:
        after a discharge that lost half the sample over the pad's rim, 3457 of 7563 slots were
        in use and the pair laws took 0.83 of 0.98 ms per step (sawdust, 1946 particles). When
        the list holds :data:`TIGHTEN_SLACK` times the capacity its pairs need and the slots
        saved over ``steps_left`` (x members) reach :data:`TIGHTEN_MIN_SLOT_STEPS`, the lists
        are rebuilt at that capacity (the history carried by particle ids, as in every rebuild;
        the rebuild also renews the reference positions, so the list's gap filter holds until
        the next one). The capacity is rounded up to 1/8 of a power of two, and the step loop
        recompiles once for each new one (similar runs share it). Should the pairs
        not fit (they rarely can: the count is the last rebuild's, with the multiplier's
        headroom), the state is returned unchanged. Right after it the pairs, their order and the
        forces are those of the larger list (bit for bit on the funnel above), but the extra
        rebuild shifts every later one, whose rows jax-md orders afresh: over a long run the
        trajectory agrees to round-off, not bit for bit (the 6 s sawdust cross-check's heap: 18.96°
        instead of 18.22° by the formula, tightened 1.16 s after release; 474 s instead of 524 s).
        The decision itself is deterministic. ``checkpoint.load`` sizes the list the same way
        (multiplier x count) when resuming."""
        if not self.pair_history:
            return state
        N, K = state.nbrs.idx.shape[-2:]
        P = state.pair_slots.shape[-1]
        used, active = (int(np.max(x)) for x in distributed.gather(_list_use(state.pair_slots, N * K, state.active)))
        # init's headroom over the particles left: parked ones have no pairs
        want = neighbors.headroom_capacity(used, self.spec.capacity_multiplier, active)
        want = min(rungs.capacity(want), max(1, (N * K) // 2))
        B = state.position.shape[0]
        if P < TIGHTEN_SLACK * want or B * (P - want) * steps_left < TIGHTEN_MIN_SLOT_STEPS:
            return state
        rebuild = self._tightened_rebuilds.get(want)
        if rebuild is None:
            rebuild = self._tightened_rebuilds[want] = jax.jit(jax.vmap(lambda s: self._rebuild(s, pair_capacity=want)))
        tight = rebuild(distributed.to_local(state))
        if union_code(tight.error) & ~union_code(state.error):
            return state  # the rebuild raised an error bit (an overflow): keep the larger lists
        return tight

    def tighten_wall_lists(self, state: State, steps_left: int, idle: Sequence[str] = ()) -> State:
        """``state`` with smaller lists of the particles near each wall where it pays, else ``state``
        itself (host side); the rule of :meth:`tighten_pair_list`, counted in wall slots.

        A wall's list grows on overflow and never shrinks on its own, and its contact geometry runs
        on every row of it: after the funnel empties, the mesh funnel's 665 rows x 16 candidate
        slots were evaluated in every step of the remaining 5 s with no particle near it. A list is
        cut back to the multiplier x the particles on it now (rounded up to 1/8 of a power of two,
        at least the wall slots of the floor list: ``wall_lists.floor_capacity`` rows of one slot,
        the same divided by the slots per row of a mesh) when it holds :data:`TIGHTEN_SLACK` times
        that and the rows x slots saved over ``steps_left`` (x members) reach
        :data:`TIGHTEN_MIN_SLOT_STEPS`. The list is refilled with the particles near the wall now (a
        mesh's: those with candidate triangles from the last rebuild), so the next rebuild finds room
        for them or, if more have come near, flags ``WALL_LIST_OVERFLOW`` and ``run`` grows it
        again. The contacts are unchanged: the rows dropped are padding or particles too far from
        the wall to touch it before the next rebuild. Scenes of up to ``wall_lists.SMALL_SCENE``
        particles keep every particle on every list (no reallocation, no recompile: the lists'
        contract there).

        ``idle`` names walls the caller expects no particle to come back to (the funnel once it has
        discharged). Such a wall with no particle near it in any member is cut to one row instead
        of the floor: the emptied mesh funnel's floor list (60 rows x 4 contact slots) cost 11 % of
        a heap-phase step with nothing on it (session 31). The expectation is only about cost: if
        particles do come near again, the next rebuild flags ``WALL_LIST_OVERFLOW`` and
        :meth:`_grow_wall_lists` regrows the list straight to the floor, so the contacts are the
        same either way."""
        unknown = sorted(set(idle) - {w.name for w in self.model.walls})
        if unknown:  # in every scene, small ones too: a misspelt name must not pass unseen where it is moot
            raise ValueError(f"tighten_wall_lists: no wall named {', '.join(map(repr, unknown))} (idle)")
        if self.n_particles <= wall_lists.SMALL_SCENE:
            return state
        B = state.position.shape[0]
        local = distributed.to_local(state)
        reach = self._refill_reach(local)
        walls = list(state.walls)
        for k, (wall, ws) in enumerate(zip(self.model.walls, local.walls, strict=True)):
            if not np.any(np.asarray(ws.enabled) > 0.5):
                continue  # a removed wall's list is one row already
            W = ws.rows.shape[-1]
            # what the refill below puts on the list: the particles near the wall now (never fewer)
            now = int(np.max(np.asarray(self._wall_list_counts(k, local, ws, reach)), initial=0))
            S = wall_lists.slots(wall, ws)
            if now == 0 and wall.name in idle:
                want = 1
            else:
                want = max(self._floor_rows(wall, ws), int(math.ceil(self.spec.capacity_multiplier * now)) + 1)
                want = min(rungs.capacity(want), self.n_particles)
            if W < TIGHTEN_SLACK * want or B * (W - want) * S * steps_left < TIGHTEN_MIN_SLOT_STEPS:
                continue
            walls[k] = self._refill_wall_list(k, local, ws, want, reach)
        if all(a is b for a, b in zip(walls, state.walls, strict=True)):
            return state
        return state.replace(walls=tuple(walls))

    def _floor_rows(self, wall, ws: WallState) -> int:
        """The fewest rows a list is cut to (or regrown to from one idle row): the wall slots of the floor
        list, ``wall_lists.floor_capacity`` rows of one slot, so fewer rows for a mesh's S slots each. A pad
        cut to its few particles while the sample was still in the funnel overflowed 16 times, with a
        recompile each, as the heap spread over it."""
        return max(1, wall_lists.floor_capacity(self.n_particles) // max(wall_lists.slots(wall, ws), 1))

    def _grow_wall_lists(self, state: State, grow: float, seen: State | None) -> tuple:
        """The wall lists after ``WALL_LIST_OVERFLOW``: each list that overflowed grows to ``grow`` x
        its capacity, at least the multiplier x the particles near its wall now and where the overflow
        was seen (``seen``, the end of the failed chunk), and is refilled; the others stay as they are.

        The flag does not say which wall overflowed. In ``seen`` it is a wall whose list is full in
        some member, or that has more particles near it than its capacity; if none is (the crowd
        near a wall has thinned out again since), every list grows. Until session 24 every list
        grew, by at least 1.1x: on the 6 s funnel run, each overflow of the pad's list as the heap
        spread (3 -> 283 rows and on) also grew the funnel's (495 -> 953 rows), which
        ``tighten_wall_lists`` then cut back; 16 overflows 0.16-0.68 s after release, each a
        recompile and a rerun chunk (7-18 s of wall time for a chunk that otherwise takes 2 s)."""
        reach = self._refill_reach(state)
        counts = [np.asarray(self._wall_list_counts(k, state, ws, reach)) for k, ws in enumerate(state.walls)]
        overflowed = [True] * len(counts)
        if seen is not None:
            seen_reach = self._refill_reach(seen)
            for k, ws in enumerate(seen.walls):
                there = np.asarray(self._wall_list_counts(k, seen, ws, seen_reach))
                full = np.any(np.all(np.asarray(ws.rows) < self.n_particles, axis=-1))
                overflowed[k] = bool(full or np.max(there, initial=0) > ws.rows.shape[-1])
                counts[k] = np.maximum(counts[k], there)
            if not any(overflowed):
                overflowed = [True] * len(counts)
        return tuple(
            self._refill_wall_list(
                k,
                state,
                ws,
                min(
                    max(  # an idle list (one row, tighten_wall_lists) that particles came back to: the floor at once
                        self._floor_rows(wall, ws),
                        wall_lists.grown_capacity(ws.rows.shape[-1], now, grow, self.spec.capacity_multiplier),
                    ),
                    self.n_particles,
                ),
                reach,
            )
            if grows
            else ws
            for k, (wall, ws, now, grows) in enumerate(
                zip(self.model.walls, state.walls, counts, overflowed, strict=True)
            )
        )

    @staticmethod
    def _grow_contact_slots(wall, ws: WallState) -> WallState:
        K = ws.contact_histogram.shape[-1] - 1
        grown = wall_lists.grown_contact_slots(wall_lists.slots(wall, ws), K)
        if grown == K:
            return ws
        return ws.replace(contact_histogram=jnp.zeros(ws.contact_histogram.shape[:-1] + (grown + 1,), jnp.int32))

    def _wall_list_counts(self, k: int, state: State, ws: WallState, reach):
        """Particles near wall ``k`` in each member, within ``reach`` ([B], :meth:`_refill_reach` of
        ``state``, which callers compute once for all walls). Jitted once per wall: ``tighten_wall_lists``
        asks after every chunk, and op by op the mesh funnel's count took 20 ms (x 315 chunks of a 6 s run)."""
        count = self._wall_count_fns.get(k)
        if count is None:
            wall, aux = self.model.walls[k], self.wall_aux[k]
            count = self._wall_count_fns[k] = jax.jit(
                jax.vmap(lambda w, x, r, reach: wall_lists.count(wall, w, aux, x, r, reach))
            )
        return count(ws, jax.lax.stop_gradient(state.position), state.radius, reach)

    def _refill_reach(self, state: State):
        """[B] the reach of a wall list filled between rebuilds: skin + attraction margin + the largest
        displacement since the last rebuild. The rebuild criterion lets a particle move a skin from
        where the last rebuild saw it (:meth:`_needs_rebuild`), so a list filled with the plain reach at
        positions already moved from there could miss a particle that comes within the margin before
        the next rebuild. (A mesh's list is the particles with candidate triangles, chosen at the last
        rebuild: the reach does not enter it.)"""
        moved = _largest_displacement(self.spec, jax.lax.stop_gradient(state.position), state.nbrs, state.active)
        return self.skin + self.model.attraction_margin + moved

    def _refill_wall_list(self, k: int, state: State, ws: WallState, capacity: int, reach) -> WallState:
        """``ws`` with its list rebuilt at ``capacity`` slots for the current positions (history carried),
        holding every particle :meth:`_wall_list_counts` counts within the same ``reach``."""
        wall, aux = self.model.walls[k], self.wall_aux[k]
        rows, hist, _ = jax.vmap(
            lambda w, x, r, reach: wall_lists.rebuild(wall, w, aux, x, r, reach, w.candidates, capacity)
        )(ws, jax.lax.stop_gradient(state.position), state.radius, reach)
        return ws.replace(rows=rows, history=hist)

    def check(self, state: State) -> None:
        """Raise SimulationError if any member has an error bit set."""
        error = distributed.gather(state.error)
        if not np.any(error):
            return
        member = int(np.argmax(error != 0))
        code = int(error[member])
        step = int(distributed.gather(state.error_step)[member])
        particle = int(distributed.gather(state.error_particle)[member])
        where = f"at step {step} (t = {step * self.model.dt:.4g} s)"
        who = f", particle {particle}" if particle >= 0 else ""
        batch = f" in batch member {member}" if error.shape[0] > 1 else ""
        raise SimulationError(
            f"simulation stopped {where}{who}{batch}: {describe(code)}",
            code=code,
            step=step,
            particle=particle,
            member=member,
        )

    def run(
        self,
        params: Params,
        state: State,
        n_steps: int,
        chunk: int = 2000,
        callback: Callable[[State, int], None] | None = None,
        max_reallocations: int = 8,
    ) -> State:
        """Advance ``n_steps`` with error checks after every chunk (see module docstring)."""
        B = state.position.shape[0]
        params = self.check_params(broadcast_batch(params, B))
        mesh = self._mesh(B)
        if mesh is None:
            advance, finish = self._jit_chunk, lambda s: s
        else:  # several devices: pad to a multiple of the device count and split the batch over them
            state = distributed.to_local(state)
            if jax.process_count() > 1:  # every process must hold the same batch
                distributed.check_same_on_all_processes("the batch size", B)
                distributed.check_same_on_all_processes(
                    "the batch (checksums of parameters and positions)", _batch_fingerprint(params, state)
                )
            (params, state), _ = distributed.pad_batch((params, state), mesh.devices.size)
            params, state = distributed.shard_batch((params, state), mesh)
            advance = self._sharded_chunk(mesh)

            def finish(s):
                return distributed.unpad_batch(distributed.to_local(s), B)

        done, reallocations = 0, 0
        while done < n_steps:
            interrupts.raise_if_requested()  # a stop request whose KeyboardInterrupt was swallowed
            n = min(chunk, n_steps - done)
            new = advance(params, state, n)
            code = union_code(distributed.gather(new.error))
            # an overflow comes first even with a fatal bit: a contact the full list would have held was missed
            # (a particle left out of a wall's list falls through the wall and overlaps what lies beyond);
            # the rerun with larger lists shows whether the fatal error is real
            if code & LIST_OVERFLOW:
                reallocations += 1
                if reallocations > max_reallocations:
                    self.check(new)
                # rerun this chunk from its start with the overflowed list(s) grown
                state = self.reallocate(
                    distributed.to_local(state), overflow=code & LIST_OVERFLOW, seen=distributed.to_local(new)
                )
                if mesh is not None:
                    state = distributed.shard_batch(state, mesh)
                continue
            self.check(new)
            state = new
            done += n
            if callback is not None:
                callback(finish(state), done)
        return finish(state)

    def prepare_for_gradient(self, params: Params, state: State, n_steps: int, margin: float = 1.3) -> State:
        """Forward-run a copy to find the capacity a differentiated rollout needs, then
        reallocate with a margin so that ``rollout`` cannot overflow (it cannot reallocate)."""
        probe = self.run(params, state, n_steps)
        idx = np.asarray(probe.nbrs.idx)
        need = int(np.max(np.sum(idx < self.n_particles, axis=-1)))
        have = state.nbrs.idx.shape[-1]
        upper = (idx < self.n_particles) & (idx > np.arange(self.n_particles)[:, None])
        need_pairs = int(np.max(np.sum(upper, axis=(-2, -1))))
        have_pairs = state.pair_slots.shape[-1]
        grow_rows, grow_pairs = need * margin / have, need_pairs * margin / max(have_pairs, 1)
        overflow = (ErrorCode.NEIGHBOR_OVERFLOW if grow_rows > 1 else 0) | (
            ErrorCode.PAIR_OVERFLOW if grow_pairs > 1 else 0
        )
        if overflow:
            state = self.reallocate(state, grow=max(grow_rows, grow_pairs), overflow=overflow)
        return state

    # --------------------------------------------------------- wall controls
    def set_wall(self, state: State, name: str, *, enabled: bool | None = None, velocity=None, offset=None) -> State:
        """Remove/restore (``enabled``), move (``velocity`` m/s) or displace (``offset`` m) a wall.

        Removing a wall empties its list of nearby particles (one slot in scenes above
        ``wall_lists.SMALL_SCENE``: a removed plug no longer costs wall-law evaluations);
        restoring it sizes the list and fills it for the current positions at once, so
        that no contact waits for the next rebuild."""
        k = self.model.wall_index(name)
        ws = state.walls[k]
        B = ws.enabled.shape[0]
        if enabled is not None:
            ws = ws.replace(enabled=jnp.full((B,), 1.0 if enabled else 0.0, ws.enabled.dtype))
            reach = self._refill_reach(state)
            if enabled:
                now = np.asarray(self._wall_list_counts(k, state, ws, reach))
                capacity = max(
                    ws.rows.shape[-1],
                    wall_lists.floor_capacity(self.n_particles),
                    rungs.capacity(int(math.ceil(self.spec.capacity_multiplier * int(now.max(initial=0)))) + 1),
                )
            else:
                capacity = wall_lists.disabled_capacity(self.n_particles, ws.rows.shape[-1])
            ws = self._refill_wall_list(k, state, ws, min(capacity, self.n_particles), reach)
        if velocity is not None:
            ws = ws.replace(velocity=jnp.broadcast_to(jnp.asarray(velocity, ws.velocity.dtype), (B, 3)))
        if offset is not None:
            ws = ws.replace(offset=jnp.broadcast_to(jnp.asarray(offset, ws.offset.dtype), (B, 3)))
        walls = list(state.walls)
        walls[k] = ws
        return state.replace(walls=tuple(walls))
