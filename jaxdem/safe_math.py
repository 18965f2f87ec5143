"""NaN-free elementary functions for gradients at zero overlap and zero velocity.

Contract: each function equals its plain counterpart wherever that one is
smooth, and has a finite (zero) derivative at the singular point instead of
NaN/inf. This is the double-``where`` pattern: the unsafe branch never sees the
singular input, so its derivative is never evaluated there.

In :func:`safe_sqrt` and :func:`safe_divide` the expensive operation is the last
one, not a ``where`` around it: XLA's CPU backend keeps the result of an
expensive operation in memory, but recomputes cheap ones (a ``where`` and all
it depends on) in every fused loop that uses them (measured 1.3-1.5x faster
steps). Values and derivatives are those of the double-``where`` form (XLA may
then fuse them differently: trajectories agree to round-off, not bit for bit).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

TINY = 1e-30


@jax.custom_jvp
def safe_sqrt(x):
    """sqrt(max(x, 0)) with derivative 0 at x <= 0 (0 also for NaN input)."""
    return jnp.sqrt(jnp.where(x > 0, x, 0.0))


@safe_sqrt.defjvp
def _safe_sqrt_jvp(primals, tangents):
    # the double-where derivative; a custom rule because the value has no outer where
    (x,), (t,) = primals, tangents
    y = safe_sqrt(x)
    positive = x > 0
    return y, jnp.where(positive, t * (0.5 / jnp.where(positive, y, 1.0)), 0.0)


def safe_norm(v, axis=-1, keepdims=False):
    """Euclidean norm with derivative 0 at v = 0."""
    if axis == -1 and v.shape[-1] == 3:
        n = safe_sqrt(vdot(v, v))
        return n[..., None] if keepdims else n
    return safe_sqrt(jnp.sum(v * v, axis=axis, keepdims=keepdims))


def safe_divide(a, b):
    """a / b, and 0 where b == 0 (derivative 0 there)."""
    nonzero = b != 0
    return jnp.where(nonzero, a, 0.0) / jnp.where(nonzero, b, 1.0)


def safe_unit(v, axis=-1):
    """v / |v|, and the zero vector where v = 0."""
    n = safe_norm(v, axis=axis, keepdims=True)
    return safe_divide(v, n)


def vdot(a, b):
    """Dot product over the last axis of 3-vectors, written out component by
    component: XLA's CPU backend turns ``jnp.dot`` and even ``sum(axis=-1)`` of a
    size-3 axis into separate library calls that break loop fusion (measured 4x
    slower force evaluation)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def row_sum(x):
    """Sum over axis 1 (neighbour slots) as unrolled adds: XLA CPU's reduction
    kernels for short rows were measured 8x slower than one fused loop of adds."""
    if x.shape[1] > 64 or x.shape[1] == 0:  # no slots (isolated particles): a sum of nothing
        return jnp.sum(x, axis=1)
    out = x[:, 0]
    for k in range(1, x.shape[1]):
        out = out + x[:, k]
    return out
