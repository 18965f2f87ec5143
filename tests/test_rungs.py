"""The rungs static sizes are rounded to (jaxdem.rungs), and that two fills of one scene share them.

Exact checks: the rungs are integers or powers of two computed in double precision, and the
properties asked of them (never on the wrong side, idempotent, monotone, bounded excess) are
exact statements.
"""

import math

import numpy as np
import pytest

from jaxdem import rungs


def test_capacity_rungs_round_up_by_at_most_an_eighth():
    assert [rungs.capacity(n) for n in (0, 1, 16, 17, 100, 3892, 4096, 4097)] == [0, 1, 16, 18, 104, 4096, 4096, 4608]
    prev = 0
    for n in range(0, 20000, 7):
        r = rungs.capacity(n)
        assert n <= r <= max(16, math.ceil(1.125 * n)), n
        assert rungs.capacity(r) == r  # a rung maps to itself
        assert r >= prev  # monotone
        prev = r


@pytest.mark.parametrize("x", [1e-7, 1.545e-5, 0.0031642, 0.00348, 0.3, 1.0, 7.0, 123.456])
def test_length_rungs_are_on_the_safe_side_within_one_sixty_fourth_of_an_octave(x):
    up, down = rungs.length_up(x), rungs.length_down(x)
    step = 2.0 ** (1 / 64)
    assert down <= x <= up
    assert up <= x * step * (1 + 1e-12) and down >= x / step * (1 - 1e-12)
    assert rungs.length_up(up) == up and rungs.length_down(down) == down
    assert rungs.length_up(x, per_octave=4) >= up


def test_length_rungs_refuse_non_positive_values():
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="positive finite"):
            rungs.length_up(bad)


def test_list_capacities_chosen_at_run_time_are_rungs():
    """The half list and the wall lists grow (and shrink) while a run goes on; two fills whose pair
    counts differ by a few per cent get one capacity, so their steps compile to one program."""
    from jaxdem import neighbors, wall_lists

    rng = np.random.default_rng(0)
    N, K = 400, 40
    caps = set()
    for n_pairs in (3000, 3020, 3055):  # per-member counts of three fills
        idx = np.full((1, N, K), N)
        pairs = rng.choice(N * N, size=n_pairs, replace=False)
        i, j = np.minimum(pairs // N, pairs % N), np.maximum(pairs // N, pairs % N)
        keep = i < j
        slot = np.zeros(N, int)
        for a, b in zip(i[keep], j[keep], strict=True):
            if slot[a] < K:
                idx[0, a, slot[a]] = b
                slot[a] += 1
        caps.add(neighbors.pair_capacity(idx, 1.25))
    assert len(caps) == 1
    cap = caps.pop()
    assert rungs.capacity(cap) == cap and cap >= 1.25 * 3000 * 0.99
    grown = {wall_lists.grown_capacity(495, [now], 1.5, 1.25) for now in (480, 490, 500)}
    assert grown == {rungs.capacity(744)}
