"""jaxdem's rebuild of the Dense rows (``neighbors.update_rows``) against jax-md's own update.

The rows are a discrete structure, so the check is exact: the same set of partners in every
row (order within a row may differ: ours is ascending id), and the same overflow bits when a
row or a cell is too small. Positions are random polydisperse packings in a box of many cells,
with a cluster dense enough to fill cells, and particles on the box's faces (cells wrap in
jax-md's hashing; the distance test must still reject the far side)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem import neighbors


def _scene(seed: int, n: int = 400):
    rng = np.random.default_rng(seed)
    box = np.array([0.2, 0.15, 0.3])
    spread = rng.uniform(0.0, 1.0, (n // 2, 3)) * box
    cluster = 0.5 * box + rng.normal(0.0, 0.01, (n - n // 2, 3))  # dense: cells near capacity
    pos = np.concatenate([spread, cluster])
    pos[:4] = [[0.0, 0.0, 0.0], [box[0] - 1e-6, 0.0, 0.0], [0.0, box[1] - 1e-6, box[2] - 1e-6], box - 1e-6]
    spec = neighbors.NeighborSpec(cutoff=0.012, skin=0.002, box_lower=(0.0, 0.0, 0.0), box_size=tuple(box))
    return spec, jnp.asarray(np.clip(pos, 0.0, box - 1e-6), jnp.float32)


def _row_sets(idx, n):
    return [frozenset(int(j) for j in row if j < n) for row in np.asarray(idx)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rows_hold_the_pairs_of_jaxmds_update(seed):
    spec, pos = _scene(seed)
    fns = neighbors.make_neighbor_fns(spec)
    nbrs = jax.tree_util.tree_map(lambda x: x[0], neighbors.allocate_batch(fns, spec, pos[None]))
    moved = pos + jnp.asarray(np.random.default_rng(100 + seed).normal(0.0, 0.002, pos.shape), jnp.float32)
    moved = jnp.clip(moved, 0.0, jnp.asarray(spec.box_size, jnp.float32) - 1e-6)
    ours = jax.jit(neighbors.update_rows, static_argnums=0)(spec, nbrs, moved)
    theirs = jax.jit(lambda n, p: n.update(p))(nbrs, moved)
    n = pos.shape[0]
    assert ours.idx.shape == theirs.idx.shape
    assert _row_sets(ours.idx, n) == _row_sets(theirs.idx, n)
    assert int(ours.did_buffer_overflow) == int(theirs.did_buffer_overflow) == 0
    # ascending within a row, padding (n) last: a deterministic order independent of the cell layout
    rows = np.asarray(ours.idx)
    assert np.all(np.diff(rows, axis=1) >= 0)
    assert np.allclose(np.asarray(ours.reference_position), np.asarray(moved))


def test_overflow_bits_match_jaxmds():
    spec, pos = _scene(3)
    fns = neighbors.make_neighbor_fns(spec)
    nbrs = jax.tree_util.tree_map(lambda x: x[0], neighbors.allocate_batch(fns, spec, pos[None]))
    n = pos.shape[0]
    assert int(nbrs.did_buffer_overflow) == 0
    # rows too short: one slot fewer than the fullest row needs
    need = int(jnp.max(jnp.sum(nbrs.idx < n, axis=1)))
    short = dataclasses.replace(nbrs, idx=nbrs.idx[:, : need - 1], max_occupancy=need - 1)
    ours = neighbors.update_rows(spec, short, pos)
    theirs = short.update(pos)
    assert int(ours.did_buffer_overflow) == int(theirs.did_buffer_overflow) != 0
    # cells too small: one slot per cell in a packing that puts several centres in a cell
    tiny = dataclasses.replace(nbrs, cell_list_capacity=1)
    ours, theirs = neighbors.update_rows(spec, tiny, pos), tiny.update(pos)
    assert int(ours.did_buffer_overflow) == int(theirs.did_buffer_overflow) != 0
    # an overflow stays flagged through later updates, as jax-md's error code does
    again = neighbors.update_rows(spec, ours, pos)
    assert int(again.did_buffer_overflow) != 0
    assert _row_sets(neighbors.update_rows(spec, nbrs, pos).idx, n) == _row_sets(nbrs.update(pos).idx, n)
