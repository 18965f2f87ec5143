"""Complete runs already done, kept on disk, so that a killed job rerun with the same command does not redo them.

Contract: a :class:`RunCache` is a folder and an identity (a JSON-able description of the
problem: study, model, parameters, bounds, targets, optimiser). :meth:`RunCache.get` and
:meth:`RunCache.put` take the points (theta rows) and fill seeds of one call of
:func:`calibrate.rollout.run_points` and read or write its result -- per experiment, the
observables of every member, and the particle-steps spent -- in a file named by the SHA-256 of
identity, points and seeds (the points to 17 significant digits, so a point hits only itself).
Writes are atomic (a file is whole or absent). A file of another identity never matches: it has
another name, and its stored key is checked on reading too. Each file records the
:func:`~jaxdem.io.results.code_fingerprint` of the code that simulated it; a file of other code is
still read, with one warning per cache naming how it differs (delete the folder to re-simulate).

Why: after the fit, ``calibrate --study`` runs paired finite differences and chi² scans of
complete runs (up to about 150 runs on the small designs, half an hour on two cores); before this
cache, a job killed there and rerun lost all of them (the optimiser's checkpoint covers only the fit).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from jaxdem.io.results import atomic_write, code_fingerprint, warn_other_code


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot store {type(value).__name__} in the run cache")


class RunCache:
    def __init__(self, folder, identity: dict):
        self.folder = Path(folder)
        self.identity = json.dumps(identity, sort_keys=True, default=str)
        self.warned = False  # one warning per cache about runs of other code

    def _key(self, points, seeds) -> str:
        pts = [[float(f"{x:.17g}") for x in row] for row in np.atleast_2d(np.asarray(points, float))]
        return json.dumps({"identity": self.identity, "points": pts, "seeds": [int(s) for s in seeds]})

    def _path(self, key: str) -> Path:
        return self.folder / f"{hashlib.sha256(key.encode()).hexdigest()[:24]}.json"

    def get(self, points, seeds):
        """(per task, the observables of its members; particle-steps) of an earlier call, or None."""
        key = self._key(points, seeds)
        path = self._path(key)
        if not path.exists():
            return None
        stored = json.loads(path.read_text())
        if stored.get("key") != key:
            return None
        if not self.warned:
            self.warned = warn_other_code(f"a cached run in {self.folder}", stored.get("code"))
        return stored["per_task"], int(stored["particle_steps"])

    def put(self, points, seeds, per_task, particle_steps: int) -> None:
        key = self._key(points, seeds)
        entry = {"key": key, "code": code_fingerprint(), "per_task": per_task, "particle_steps": int(particle_steps)}
        text = json.dumps(entry, default=_plain)
        atomic_write(self._path(key), lambda f: f.write(text + "\n"))


__all__ = ["RunCache"]
