"""Result files: atomic JSON writes and the provenance every result records.

Contract: :func:`write_json` never leaves a half-written file (write to a
temporary file in the same folder, fsync, rename). :func:`provenance` gives the
versions of jaxdem and its numerical dependencies, the platform, the device and
:func:`code_fingerprint` (the source that computed the result: a version number
does not change while the code is developed), recorded in every result file
together with parameters and seeds. :func:`warn_other_code` is what a resumed job
says when what it reads back was computed by other code.
"""

from __future__ import annotations

import functools
import hashlib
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


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """16 hex digits of the SHA-256 of the code that computes results: every ``.py``, ``.toml`` and
    ``.csv`` file of the ``jaxdem`` and ``calibrate`` packages (presets and designs included), by path
    relative to the folder holding them and by content."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for package in ("jaxdem", "calibrate"):
        base = root / package
        if not base.is_dir():
            continue
        for f in sorted(base.rglob("*")):
            if f.suffix in (".py", ".toml", ".csv") and f.is_file() and "__pycache__" not in f.parts:
                h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def warn_other_code(what: str, stored: str | None) -> bool:
    """Print (stderr) that ``what`` was computed by other code than this one, if ``stored`` (its
    :func:`code_fingerprint`) says so; True if it did. A job resumes anyway -- results of other code
    are the user's to keep or delete, never a silent substitution."""
    if stored is None or stored == code_fingerprint():
        return False
    print(
        f"warning: {what} was computed by other code (fingerprint {stored}, this code {code_fingerprint()}); "
        "it is reused as it is -- delete it to compute it again with this code",
        file=sys.stderr,
    )
    return True


def provenance() -> dict:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    versions["python"] = sys.version.split()[0]
    info = {"versions": versions, "code": code_fingerprint(), "platform": platform.platform()}
    try:
        import jax

        info["devices"] = [str(d) for d in jax.devices()]
    except Exception:  # pragma: no cover - provenance must never fail a run
        info["devices"] = []
    return info
