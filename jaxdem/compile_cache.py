"""XLA's persistent compilation cache for jaxdem's commands and tests.

Contract: :func:`enable` points JAX's on-disk compilation cache at one folder, so
a program compiled once (a funnel chunk of a given batch size and list
capacities, a gradient window) is read back instead of recompiled by every later
process that builds the same program. Why it matters here: on the CPU a DEM
chunk takes 5-15 s to compile and a small job compiles dozens of them, so a
resumed calibration, a second ``compare`` of the same study or the test suite
spend most of their wall time compiling (measured: 232 s of the 254 s of the
tiny whole-workflow test).

The folder is ``$JAXDEM_COMPILATION_CACHE`` if set (``off``, ``0`` or an empty
value switch the cache off), else ``$XDG_CACHE_HOME/jaxdem/xla`` (default
``~/.cache/jaxdem/xla``). Entries are keyed by JAX on the program, the compile
options, the devices and the jax/jaxlib versions, so a stale entry is never
used; deleting the folder is always safe. Every program is stored, the small
ones too (``min_compile_s`` = 0): a funnel run also compiles some 400 small
programs outside its chunks (the list reallocations and refills, jax-md's
allocation, the result's metrics: eager operations, one program each), and
reading them back is cheaper than compiling them. Measured in session 28 on the
1946-particle cross-check scene run to 1.5 s after release (``run_aor``, seed 2), in a
new process with the cache warm: 166.8 s against 183.3 s with only the programs
of 0.5 s or more stored (162.4 against 176.1 s with the two run in the other order); with the cache
empty, storing them all cost nothing measurable (205.8 against 211.5 s). The
folder then holds ~420 entries (13 MB) for that scene, and it is not trimmed:
JAX's size limit needs the ``filelock`` package, which jaxdem does not pull in.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

OFF = {"", "0", "off", "false", "no"}


def cache_dir() -> Path | None:
    """The folder the cache uses, or None when it is switched off."""
    value = os.environ.get("JAXDEM_COMPILATION_CACHE")
    if value is not None:
        return None if value.strip().lower() in OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxdem" / "xla"


def enable(min_compile_s: float = 0.0) -> Path | None:
    """Switch the persistent cache on (idempotent); returns its folder, or None if off or unusable."""
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run without the cache rather than fail the job
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
