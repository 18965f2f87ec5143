"""Compiled programs shared by the Simulations of one process that describe the same static scene.

Contract: :func:`static_key` turns an object (a model, a spec, arrays, tuples,
dataclasses, named tuples) into a hashable key that two objects share exactly
when their contents are equal: numbers by value, arrays by shape, dtype and
bytes, dataclasses and named tuples field by field; anything else (a function,
an effect's plug-in) by identity, so that it is never mistaken for another.
:class:`ProgramRegistry` maps such keys to a :class:`Programs` record (the
jitted callables of one Simulation and the dictionaries of the programs it
builds on demand), keeping the most recently used ``capacity`` of them.

Why: ``jax.jit`` caches a traced and compiled program on the function object,
and a Simulation's functions are its own bound methods. Every new Simulation
of the same scene (the next seed of a cross-check, the next iteration of a
calibration, the next experiment of a study with the same material) traced,
lowered and compiled every program again: 40 s per 1.3 s funnel run on this
2-core machine with the persistent compilation cache warm (it saves XLA's
compile, not JAX's tracing and lowering, nor the hundreds of small programs
below its size threshold). A Simulation whose key is already registered
takes the owner's programs instead. That is exact, not approximate: the key
covers every attribute the traced code reads, and the few it leaves out (the
particles' radii and types, which live in the state, and the largest radius
used by host-side checks) are not read by any traced function
(``Simulation._static_fields`` names what is covered). Module-level switches
read while tracing are not in the key: code that flips one (an A/B of two
implementations in one process) calls ``REGISTRY.clear()`` after it, or sets
``JAXDEM_SHARED_PROGRAMS=0``, which switches the sharing off.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import hashlib
import os
import threading
from collections.abc import Callable

import numpy as np


def static_key(obj):
    """A hashable key of ``obj``'s contents (see the module docstring)."""
    if obj is None or isinstance(obj, (bool, int, str, bytes)):
        return (type(obj).__name__, obj)
    if isinstance(obj, float):
        return ("float", obj.hex())
    if isinstance(obj, (np.generic,)):
        return ("np", obj.dtype.str, obj.tobytes())
    if isinstance(obj, enum.Enum):
        return ("enum", type(obj).__qualname__, obj.name)
    if isinstance(obj, np.dtype):
        return ("dtype", obj.str)
    if hasattr(obj, "shape") and hasattr(obj, "dtype") and hasattr(obj, "__array__"):  # numpy or jax array
        a = np.asarray(obj)
        return ("array", a.shape, a.dtype.str, hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest())
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):  # a named tuple
        return (type(obj).__qualname__, tuple((f, static_key(getattr(obj, f))) for f in obj._fields))
    if isinstance(obj, (tuple, list)):
        return (type(obj).__name__, tuple(static_key(x) for x in obj))
    if isinstance(obj, dict):
        return ("dict", tuple(sorted((repr(k), static_key(v)) for k, v in obj.items())))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = tuple((f.name, static_key(getattr(obj, f.name))) for f in dataclasses.fields(obj))
        return (type(obj).__module__, type(obj).__qualname__, fields)
    # a function or any other object: by identity (the registry keeps it alive, so the id is not reused)
    return ("id", type(obj).__qualname__, id(obj))


@dataclasses.dataclass
class Programs:
    """The jitted callables of the Simulation that first built them, and its on-demand program caches."""

    owner: object  # the Simulation the callables are bound to (kept alive with them)
    jit_step: Callable
    jit_chunk: Callable
    jit_rebuild: Callable
    sharded_chunks: dict = dataclasses.field(default_factory=dict)
    tightened_rebuilds: dict = dataclasses.field(default_factory=dict)
    wall_count_fns: dict = dataclasses.field(default_factory=dict)


class ProgramRegistry:
    """Least-recently-used map from :func:`static_key` keys to :class:`Programs`."""

    def __init__(self, capacity: int = 8):
        self.capacity = int(capacity)
        self._entries: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0

    def get_or_add(self, key, make: Callable[[], Programs]) -> Programs:
        with self._lock:
            programs = self._entries.get(key)
            if programs is not None:
                self._entries.move_to_end(key)
                self.hits += 1
                return programs
            programs = make()
            if self.capacity > 0:
                self._entries[key] = programs
                while len(self._entries) > self.capacity:
                    self._entries.popitem(last=False)
            return programs

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)


def _default_capacity() -> int:
    """``$JAXDEM_SHARED_PROGRAMS`` scenes (default 8); 0 (or ``off``) switches the sharing off."""
    value = os.environ.get("JAXDEM_SHARED_PROGRAMS", "8").strip().lower()
    if value in ("off", "no", "false", ""):
        return 0
    try:
        return max(0, int(value))
    except ValueError:
        raise ValueError(f"JAXDEM_SHARED_PROGRAMS must be a number of scenes or 'off', got '{value}'") from None


REGISTRY = ProgramRegistry(_default_capacity())
