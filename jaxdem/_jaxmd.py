"""Import only the parts of jax-md that jaxdem uses (``partition``, ``space``).

``import jax_md`` executes its package ``__init__``, which imports every
submodule; on the development machine that took 7.7 s, 4.5 s of it in
``jax_md.rigid_body`` alone, versus about 0.3 s for ``partition`` and ``space``.
If jax-md has not been imported yet, we register a lightweight package object
whose submodules load on first attribute access (``jax_md.energy`` still works,
it is just imported when first used), then import the two modules we need.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types
import warnings


class _LazyPackage(types.ModuleType):
    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return importlib.import_module(f"{self.__name__}.{name}")


def partition_and_space():
    if "jax_md" not in sys.modules:
        spec = importlib.util.find_spec("jax_md")
        if spec is None or not spec.submodule_search_locations:
            raise ImportError("jax-md is not installed: pip install jax-md")
        package = _LazyPackage("jax_md")
        package.__path__ = list(spec.submodule_search_locations)
        package.__spec__ = spec
        package.__file__ = spec.origin
        sys.modules["jax_md"] = package
    partition = importlib.import_module("jax_md.partition")
    space = importlib.import_module("jax_md.space")
    # jax-md 0.2.29's all-pairs (no cell list) update scatters int64 ids into an int32 array; JAX warns
    # about the cast on every trace. The ids are < N, so the cast is exact: silence exactly that warning.
    warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)
    return partition, space
