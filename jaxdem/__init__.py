"""jaxdem: batched, differentiable discrete element simulation in JAX.

Public API: :class:`~jaxdem.model.Model`, :class:`~jaxdem.simulation.Simulation`,
:func:`~jaxdem.params.make_params`, the walls in :mod:`jaxdem.walls`, the laws in
:mod:`jaxdem.contact`, effects in :mod:`jaxdem.effects`.

Importing jaxdem enables 64-bit types in JAX (``jax_enable_x64``) so that float64
is available for gradient checks; forward runs choose their dtype explicitly
(``Model.dtype``, float32 by default).

On the CPU, XLA 0.10's YNNPACK reduction fusions were measured 3-8x slower than
plain loop fusion for the short per-particle reductions of a DEM step, so they
are switched off here; so are XLA 0.10's new CPU fusion emitters, whose code for
the pair laws' ~60 loop fusions ran slower, compiled slower and held more memory
than the older elemental emitter (2-core machine, pile of 2000 spheres,
alternating runs: 2.5-3.2e6 -> 2.7-3.7e6 particle-steps/s for one member,
2.5-3.4e6 -> 4.2e6 for a batch of 8, compile 4.1 -> 2.8 s, peak RSS 800 -> 480 MB;
``jaxdem verify --quick`` without cache 122 -> 99 s, identical pass/fail, values
equal to the last bits). ``JAXDEM_KEEP_XLA_FLAGS=1`` leaves XLA_FLAGS untouched;
a flag already present in XLA_FLAGS is not overridden. This only works if jaxdem
is imported before JAX runs its first computation.

The ``jaxdem`` commands keep XLA's persistent compilation cache
(:mod:`jaxdem.compile_cache`); library code gets it when
``JAXDEM_COMPILATION_CACHE`` names a folder.
"""

import os

# (flag name, setting): CPU code-generation choices measured faster for DEM steps (see above)
_CPU_FLAGS = (("xla_cpu_experimental_ynn_fusion_type", ""), ("xla_cpu_use_fusion_emitters", "false"))
if not os.environ.get("JAXDEM_KEEP_XLA_FLAGS"):
    from importlib.metadata import PackageNotFoundError, version

    try:
        _jaxlib = version("jaxlib")
    except PackageNotFoundError:  # pragma: no cover
        _jaxlib = ""
    if _jaxlib.startswith("0.10."):  # XLA refuses unknown flags: only set them where they are known to exist
        _flags = os.environ.get("XLA_FLAGS", "")
        _add = [f"--{name}={value}" for name, value in _CPU_FLAGS if name not in _flags]
        os.environ["XLA_FLAGS"] = " ".join([_flags, *_add]).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

if os.environ.get("JAXDEM_COMPILATION_CACHE"):  # library use opts in; the commands always use a cache
    from .compile_cache import enable as _enable_cache

    _enable_cache()

__version__ = "0.1.0"
