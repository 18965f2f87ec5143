"""jaxdem: batched, differentiable discrete element simulation in JAX.

Public API: :class:`~jaxdem.model.Model`, :class:`~jaxdem.simulation.Simulation`,
:func:`~jaxdem.params.make_params`, the walls in :mod:`jaxdem.walls`, the laws in
:mod:`jaxdem.contact`, effects in :mod:`jaxdem.effects`.

Importing jaxdem enables 64-bit types in JAX (``jax_enable_x64``) so that float64
is available for gradient checks; forward runs choose their dtype explicitly
(``Model.dtype``, float32 by default).

On the CPU, XLA 0.10's YNNPACK reduction fusions were measured 3-8x slower than
plain loop fusion for the short per-particle reductions of a DEM step, so they
are switched off here (``JAXDEM_KEEP_XLA_FLAGS=1`` leaves XLA_FLAGS untouched).
This only works if jaxdem is imported before JAX runs its first computation.

The ``jaxdem`` commands keep XLA's persistent compilation cache
(:mod:`jaxdem.compile_cache`); library code gets it when
``JAXDEM_COMPILATION_CACHE`` names a folder.
"""

import os

_YNN_OFF = "--xla_cpu_experimental_ynn_fusion_type="
if not os.environ.get("JAXDEM_KEEP_XLA_FLAGS") and "ynn_fusion_type" not in os.environ.get("XLA_FLAGS", ""):
    from importlib.metadata import PackageNotFoundError, version

    try:
        _jaxlib = version("jaxlib")
    except PackageNotFoundError:  # pragma: no cover
        _jaxlib = ""
    if _jaxlib.startswith("0.10."):  # the flag is experimental: only set it where it is known to exist
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _YNN_OFF).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

if os.environ.get("JAXDEM_COMPILATION_CACHE"):  # library use opts in; the commands always use a cache
    from .compile_cache import enable as _enable_cache

    _enable_cache()

__version__ = "0.1.0"
