"""Result files: atomic JSON writes and the provenance every result records.

Contract: :func:`write_json` never leaves a half-written file (write to a
temporary file in the same folder, fsync, rename). :func:`provenance` gives the
versions of jaxdem and its numerical dependencies, the platform and the device,
recorded in every result file together with parameters and seeds.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

PACKAGES = ("jaxdem", "jax", "jaxlib", "jax-md", "optax", "numpy", "h5py", "trimesh")


def _default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _clean(obj):
    """Replace NaN/inf (not valid JSON) by None, recursively."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def atomic_write(path, write, binary: bool = False) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, fsync, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path, data) -> None:
    text = json.dumps(_clean(json.loads(json.dumps(data, default=_default))), indent=2)
    atomic_write(path, lambda f: f.write(text + "\n"))


def provenance() -> dict:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    versions["python"] = sys.version.split()[0]
    info = {"versions": versions, "platform": platform.platform()}
    try:
        import jax

        info["devices"] = [str(d) for d in jax.devices()]
    except Exception:  # pragma: no cover - provenance must never fail a run
        info["devices"] = []
    return info
