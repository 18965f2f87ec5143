"""Checkpoints of a batched simulation state: save atomically, resume exactly.

Contract: :func:`save` writes every array of a :class:`~jaxdem.state.State`
(and a JSON-able ``meta`` dict) to one ``.npz`` file via a temporary file and a
rename, so a crash during the write leaves the previous checkpoint intact.
:func:`load` rebuilds a state for a given :class:`~jaxdem.simulation.Simulation`:
the neighbour list is allocated afresh for the saved positions and the contact
history is remapped onto it by partner id, so a resumed run continues with the
same forces even though the list's capacity may differ.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbors
from .contact.geometry import ContactHistory
from .io.results import atomic_write
from .state import State, WallState

_STATE_FIELDS = (
    "position",
    "velocity",
    "angular_velocity",
    "radius",
    "type_id",
    "active",
    "step",
    "error",
    "error_step",
    "error_particle",
    "n_rebuilds",
)
_WALL_FIELDS = ("enabled", "offset", "velocity", "offset_at_build", "candidates", "rows", "contact_histogram")


def save(path, state: State, meta: dict | None = None) -> None:
    arrays = {f: np.asarray(getattr(state, f)) for f in _STATE_FIELDS}
    arrays["nbr_idx"] = np.asarray(state.nbrs.idx)
    arrays["pair_slots"] = np.asarray(state.pair_slots)
    arrays["history_tangential"] = np.asarray(state.history.tangential)
    arrays["history_rolling"] = np.asarray(state.history.rolling)
    for k, ws in enumerate(state.walls):
        for f in _WALL_FIELDS:
            arrays[f"wall{k}_{f}"] = np.asarray(getattr(ws, f))
        arrays[f"wall{k}_history_tangential"] = np.asarray(ws.history.tangential)
        arrays[f"wall{k}_history_rolling"] = np.asarray(ws.history.rolling)
    arrays["meta"] = np.frombuffer(json.dumps(meta or {}).encode(), dtype=np.uint8)
    atomic_write(path, lambda f: np.savez(f, **arrays), binary=True)


def read_meta(path) -> dict:
    with np.load(path) as data:
        return json.loads(bytes(data["meta"]).decode())


def load(path, sim, template: State) -> tuple[State, dict]:
    """State saved at ``path``, rebuilt on ``template`` (a state of the same simulation)."""
    with np.load(path) as data:
        d = {k: data[k] for k in data.files}
    meta = json.loads(bytes(d.pop("meta")).decode())
    dt = template.position.dtype
    values = {f: jnp.asarray(d[f], getattr(template, f).dtype) for f in _STATE_FIELDS}
    nbrs = sim.allocate_neighbors(values["position"])  # as Simulation.init sizes them
    old_idx = jnp.asarray(d["nbr_idx"])
    B, N, K = old_idx.shape
    old_history = ContactHistory(jnp.asarray(d["history_tangential"], dt), jnp.asarray(d["history_rolling"], dt))
    if "pair_slots" in d:
        old_slots = jnp.asarray(d["pair_slots"])
    else:  # a checkpoint of an older version: every pair i < j of its rows
        old_slots = jax.vmap(lambda idx: neighbors.pair_slots(idx, max(1, N * K // 2))[0])(old_idx)
    if sim.pair_history and old_history.tangential.ndim == 4:  # saved on the rows: pick the slots of the pairs
        old_history = jax.tree_util.tree_map(
            lambda h: jax.vmap(lambda hb, sb: hb.reshape(N * K, 3)[jnp.minimum(sb, N * K - 1)])(h, old_slots),
            old_history,
        )
    x, r = values["position"], values["radius"]
    P = neighbors.pair_capacity(nbrs.idx, sim.spec.capacity_multiplier, 0, x, r, sim.pair_reach)
    pair_slots = jax.vmap(lambda idx, xb, rb: neighbors.pair_slots(idx, P, xb, rb, sim.pair_reach)[0])(nbrs.idx, x, r)
    history = jax.vmap(sim._carry_history)(old_idx, old_slots, nbrs.idx, pair_slots, old_history)
    walls = []
    for k, ws in enumerate(template.walls):
        if f"wall{k}_rows" not in d:  # a checkpoint of an older version: every particle in the list
            d[f"wall{k}_rows"] = np.broadcast_to(np.arange(N, dtype=np.int32), (B, N))
        if f"wall{k}_contact_histogram" not in d:  # older: the simulation's initial contact slots
            d[f"wall{k}_contact_histogram"] = np.asarray(ws.contact_histogram)
        walls.append(
            WallState(
                **{f: jnp.asarray(d[f"wall{k}_{f}"], getattr(ws, f).dtype) for f in _WALL_FIELDS},
                history=ContactHistory(
                    jnp.asarray(d[f"wall{k}_history_tangential"], dt), jnp.asarray(d[f"wall{k}_history_rolling"], dt)
                ),
            )
        )
    # the wall lists are the saved ones, built at the last rebuild before the save, the rows above at the
    # saved positions: the first step rebuilds them all at one reference (Simulation._needs_rebuild)
    stale = jnp.ones_like(template.lists_stale)
    state = template.replace(
        nbrs=nbrs, history=history, pair_slots=pair_slots, walls=tuple(walls), lists_stale=stale, **values
    )
    return state, meta
