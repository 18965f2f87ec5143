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
equal to the last bits).

The host is also split into one CPU device per usable core
(``--xla_force_host_platform_device_count``), so that a batch runs its members on
all cores side by side (:mod:`jaxdem.distributed` shards every batch over the
devices) instead of one member at a time with every core on each of its small
loops: XLA's thread pool gains little on a step of a few thousand particles (one
member on one core: 0.64 ms per step; on two cores: 0.54-0.73 ms, varying from
process to process). Measured on the 2-core machine, pile of 2000 spheres, float32,
ms per step of the whole batch, one device -> two: B = 2 1.33 -> 0.76, B = 3
2.13 -> 1.60, B = 4 2.74 -> 1.46, B = 8 3.73 -> 2.85. A run of one member stays
on one device. ``JAXDEM_CPU_DEVICES=N`` sets the count (1: one device, the former
default); results of a sharded batch equal the unsharded ones in every discrete
quantity and to a few ulps in floating point (``tests/test_sharding.py``).

A device of a sharded batch waits at each step's collective for the others; on a loaded
machine a device thread can be starved for tens of seconds, and XLA's default (abort the
process a minute into the wait) is raised to 10 minutes.

``JAXDEM_KEEP_XLA_FLAGS=1`` leaves XLA_FLAGS untouched; a flag already present in
XLA_FLAGS is not overridden. This only works if jaxdem is imported before JAX
runs its first computation.

The ``jaxdem`` commands keep XLA's persistent compilation cache
(:mod:`jaxdem.compile_cache`); library code gets it when
``JAXDEM_COMPILATION_CACHE`` names a folder.
"""

import os

# (flag name, setting): CPU code-generation choices measured faster for DEM steps (see above), and
# how long a device of a sharded batch may wait at a collective for the others. XLA's default (a
# warning after 20 s, abort 40 s later) killed a full calibration job: SIGABRT in the all-gather of a
# 2-device batch of 9, an hour in, on the 2-core machine shared with another job and the test suite,
# where the job's rate had fallen to 40 % (session 38). A starved device thread catches up, so a wait
# is reported after 60 s and the process ends after 10 minutes (a true deadlock; the job resumes from
# its checkpoint when rerun). The terminate flag alone leaves XLA's 40 s in place (measured: a device
# held back 75 s aborted with it, finished with both; tests/test_sharding.py holds one back 110 s).
_CPU_FLAGS = (
    ("xla_cpu_experimental_ynn_fusion_type", ""),
    ("xla_cpu_use_fusion_emitters", "false"),
    ("xla_cpu_collective_call_warn_stuck_timeout_seconds", "60"),
    ("xla_cpu_collective_call_terminate_timeout_seconds", "600"),
)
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
    _flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in _flags:
        _cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        try:
            _cpu_devices = int(os.environ.get("JAXDEM_CPU_DEVICES", _cores))
        except ValueError:
            raise ValueError(
                f"JAXDEM_CPU_DEVICES must be a whole number, got {os.environ['JAXDEM_CPU_DEVICES']!r}"
            ) from None
        if _cpu_devices < 1:
            raise ValueError(f"JAXDEM_CPU_DEVICES must be at least 1, got {_cpu_devices}")
        if _cpu_devices > 1:
            os.environ["XLA_FLAGS"] = f"{_flags} --xla_force_host_platform_device_count={_cpu_devices}".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

if os.environ.get("JAXDEM_COMPILATION_CACHE"):  # library use opts in; the commands always use a cache
    from .compile_cache import enable as _enable_cache

    _enable_cache()

__version__ = "0.1.0"
