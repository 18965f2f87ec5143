"""The compile clock counts what JAX spends tracing and compiling, and nothing else."""

import jax
import jax.numpy as jnp

from jaxdem.compile_clock import CompileClock


def test_a_compile_is_counted_and_a_cached_call_is_not():
    def f(x):
        return jnp.sin(x) * 2.0 + x**3

    g = jax.jit(f)
    x = jnp.arange(7.0)
    with CompileClock() as clock:
        g(x).block_until_ready()
    first, n = clock.seconds, clock.count
    assert first > 0 and n >= 1  # this shape was never compiled: at least one backend compile
    with clock:  # reopened: the jitted call is dispatched from JAX's in-memory cache, no compile event
        g(x).block_until_ready()
    assert clock.seconds == first and clock.count == n
    g(jnp.arange(9.0)).block_until_ready()  # a new shape compiles, but the clock is closed
    assert clock.seconds == first and clock.count == n
