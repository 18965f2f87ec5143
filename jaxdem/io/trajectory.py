"""Trajectory files: HDF5 frames appended during a run, and an XDMF 3 index for ParaView.

Contract
--------
File layout written by :class:`TrajectoryWriter` (SI units, N particles, T frames):

* ``/time`` [T] float64: simulated time of each frame (s)
* ``/position`` [T, N, 3] float32: particle centres (m)
* ``/velocity`` [T, N, 3] float32: translational velocities (m/s); NaN if not given
* ``/active`` [T, N] uint8: 1 = in the simulation, 0 = removed
* ``/radius`` [N] float64: radii (m); NaN if not given
* ``/type`` [N] int32: material / species index
* ``/connectivity`` [N, 1] int32: 0..N-1, one Polyvertex cell per particle (for XDMF)

``active`` is stored as uint8 rather than HDF5's enum-bool so that XDMF readers
can load it. Root attributes hold the user's ``attrs`` (scalars and strings as
they are, nested values as JSON strings, listed in the JSON attribute
``json_attrs``) plus ``format`` and ``n_particles``.

Crash safety and resuming: ``open(resume_after=t)`` continues an existing file,
keeping its frames up to ``t``. The datasets are chunked one frame per chunk and resizable; the
file is opened in HDF5 SWMR mode (single writer, multiple readers) and flushed
after every frame, so every completed frame survives a crash of the writer and
can be read while the run is going (``h5py.File(path, "r", swmr=True)``).

:func:`write_xdmf` writes an XDMF 3 file (temporal collection of Polyvertex
grids, hyperslabs into the HDF5 datasets by relative file name) that ParaView
opens with its XDMF reader; radius, velocity, active and type are point
attributes.
"""

from __future__ import annotations

import json
import os
from xml.etree import ElementTree as ET

import h5py
import numpy as np

from jaxdem.errors import ParameterError

__all__ = ["TrajectoryWriter", "read_trajectory", "write_xdmf"]

FORMAT = "jaxdem-trajectory-1"


def _attr_value(key: str, value):
    """HDF5-storable form of an attribute: scalars and strings as is, the rest as JSON."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, float, str, np.integer, np.floating)):
        return value
    try:
        return json.dumps(value, default=_json_default, sort_keys=True)
    except TypeError as err:
        raise ParameterError(f"attrs[{key!r}] is not JSON-serialisable: {err}") from None


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _frames_up_to(times, t: float) -> int:
    """How many frames lie at or before ``t`` (a relative tolerance: times are sums of float steps)."""
    return int(np.searchsorted(times, t * (1 + 1e-9) + 1e-12, side="right"))


class TrajectoryWriter:
    """Append frames of an N-particle run to an HDF5 file.

    Use as a context manager::

        with TrajectoryWriter("run.h5", n, {"seed": 3, "params": {...}}, radius=r) as w:
            for t, state in ...:
                w.write_frame(t, state.position, state.velocity, state.active)
        write_xdmf("run.h5")

    Args:
      path_h5: output file (overwritten).
      n_particles: N, fixed for the file.
      attrs: run metadata (versions, parameters, seed); nested values become
        JSON strings.
      radius: [N] radii (m); NaN when not given.
      particle_type: [N] integer type per particle; 0 when not given.
    """

    def __init__(
        self,
        path_h5: str | os.PathLike,
        n_particles: int,
        attrs: dict | None = None,
        *,
        radius=None,
        particle_type=None,
    ):
        if int(n_particles) != n_particles or n_particles < 1:
            raise ParameterError(f"n_particles must be a positive integer, got {n_particles!r}")
        self.path = os.fspath(path_h5)
        self.n = int(n_particles)
        self.attrs = dict(attrs or {})
        reserved = {"format", "n_particles", "json_attrs"} & set(map(str, self.attrs))
        if reserved:
            raise ParameterError(f"attrs keys {sorted(reserved)} are reserved by the file format")
        self._radius = self._static(radius, "radius", np.float64, np.nan)
        self._type = self._static(particle_type, "particle_type", np.int32, 0)
        self._file: h5py.File | None = None
        self.n_frames = 0

    def _static(self, value, name, dtype, fill):
        if value is None:
            return np.full(self.n, fill, dtype=dtype)
        arr = np.asarray(value)
        if arr.shape != (self.n,):
            raise ParameterError(f"{name} must have shape [{self.n}], got {arr.shape}")
        return arr.astype(dtype)

    # context manager -------------------------------------------------------
    def __enter__(self) -> TrajectoryWriter:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self, resume_after: float | None = None) -> None:
        """Create the file; with ``resume_after`` (the simulated time of the checkpoint a run
        resumes from), continue an existing trajectory of the same particle count instead, keeping
        its frames up to that time and dropping later ones (written after the checkpoint, they
        will be written again). A file that is missing, unreadable or of another layout is
        replaced by a new one."""
        if resume_after is not None and self._reopen(resume_after):
            return
        # libver="latest" is required for SWMR
        f = h5py.File(self.path, "w", libver="latest")
        n = self.n
        f.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(256,))
        f.create_dataset("position", shape=(0, n, 3), maxshape=(None, n, 3), dtype=np.float32, chunks=(1, n, 3))
        f.create_dataset("velocity", shape=(0, n, 3), maxshape=(None, n, 3), dtype=np.float32, chunks=(1, n, 3))
        f.create_dataset("active", shape=(0, n), maxshape=(None, n), dtype=np.uint8, chunks=(1, n))
        f.create_dataset("radius", data=self._radius)
        f.create_dataset("type", data=self._type)
        f.create_dataset("connectivity", data=np.arange(n, dtype=np.int32).reshape(n, 1))
        f.attrs["format"] = FORMAT
        f.attrs["n_particles"] = n
        encoded = []  # keys whose value was JSON-encoded, so readers decode only those
        for key, value in self.attrs.items():
            stored = _attr_value(str(key), value)
            if stored is not value and isinstance(stored, str):
                encoded.append(str(key))
            f.attrs[str(key)] = stored
        f.attrs["json_attrs"] = json.dumps(encoded)
        # attributes cannot be added once SWMR is on: everything static is written above
        f.swmr_mode = True
        f.flush()
        self._file = f

    def _reopen(self, resume_after: float) -> bool:
        if not os.path.exists(self.path):
            return False
        try:
            f = h5py.File(self.path, "a", libver="latest")
        except OSError:
            # A writer killed while the file was open in SWMR mode leaves it marked as open for
            # writing, and HDF5 refuses to open it for writing again; reading still works. Copy the
            # frames up to the checkpoint into a new file (nothing if they cannot be read either).
            return self._recover(resume_after)
        try:
            ok = f.attrs.get("format") == FORMAT and int(f.attrs.get("n_particles", -1)) == self.n
            if ok:
                times = f["time"][:]
                keep = _frames_up_to(times, resume_after)
                for name in ("time", "position", "velocity", "active"):
                    f[name].resize(keep, axis=0)
                f.swmr_mode = True
                f.flush()
        except Exception:
            f.close()
            raise
        if not ok:
            f.close()
            return False
        self._file, self.n_frames = f, keep
        return True

    def _recover(self, resume_after: float) -> bool:
        old = self.path + ".crashed"
        os.replace(self.path, old)
        try:
            with h5py.File(old, "r", swmr=True) as f:
                ok = f.attrs.get("format") == FORMAT and int(f.attrs.get("n_particles", -1)) == self.n
                if ok:
                    times = f["time"][:]
                    keep = _frames_up_to(times, resume_after)
                    frames = [(times[k], f["position"][k], f["velocity"][k], f["active"][k]) for k in range(keep)]
        except OSError:
            ok = False
        self.open()
        if ok:
            for t, x, v, a in frames:
                self.write_frame(float(t), x, v, a.astype(bool))
        os.remove(old)
        return True

    def write_frame(self, time: float, position, velocity=None, active=None) -> None:
        """Append one frame (position [N,3] m, velocity [N,3] m/s, active [N] bool) and flush."""
        if self._file is None:
            raise RuntimeError("TrajectoryWriter is not open: use it as a context manager or call open()")
        pos = np.asarray(position, dtype=np.float32)
        if pos.shape != (self.n, 3):
            raise ParameterError(f"position must have shape [{self.n}, 3], got {pos.shape}")
        vel = np.full((self.n, 3), np.nan, np.float32) if velocity is None else np.asarray(velocity, np.float32)
        if vel.shape != (self.n, 3):
            raise ParameterError(f"velocity must have shape [{self.n}, 3], got {vel.shape}")
        act = np.ones(self.n, np.uint8) if active is None else np.asarray(active, dtype=bool).astype(np.uint8)
        if act.shape != (self.n,):
            raise ParameterError(f"active must have shape [{self.n}], got {act.shape}")
        if not np.isfinite(time):
            raise ParameterError(f"time must be finite, got {time!r}")
        f, t = self._file, self.n_frames
        # data first, time last: a reader that sees time[t] sees the whole frame
        for name, data in (("position", pos), ("velocity", vel), ("active", act)):
            f[name].resize(t + 1, axis=0)
            f[name][t] = data
            f[name].flush()
        f["time"].resize(t + 1, axis=0)
        f["time"][t] = float(time)
        f["time"].flush()
        f.flush()
        self.n_frames = t + 1

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def read_trajectory(path_h5: str | os.PathLike) -> dict:
    """Load a whole trajectory into numpy arrays (``time``, ``position``, ...,
    ``attrs``; JSON attribute strings are decoded). Frames are cut to the
    length of ``/time`` so a file from a crashed run reads consistently."""
    with h5py.File(path_h5, "r", swmr=True) as f:
        t = f["time"].shape[0]
        out = {name: f[name][:t] for name in ("time", "position", "velocity", "active")}
        out["active"] = out["active"].astype(bool)
        out["radius"] = f["radius"][()]
        out["type"] = f["type"][()]
        encoded = set(json.loads(f.attrs.get("json_attrs", "[]")))
        attrs = {}
        for key, value in f.attrs.items():
            if key == "json_attrs":
                continue
            if isinstance(value, bytes):
                value = value.decode()
            if isinstance(value, np.generic):
                value = value.item()
            attrs[key] = json.loads(value) if key in encoded else value
        out["attrs"] = attrs
    return out


_XDMF_TYPES = {  # numpy kind/size -> (NumberType, Precision)
    ("f", 4): ("Float", "4"),
    ("f", 8): ("Float", "8"),
    ("i", 4): ("Int", "4"),
    ("i", 8): ("Int", "8"),
    ("u", 1): ("UChar", "1"),
}


def _hdf_item(parent, h5name: str, dset: h5py.Dataset) -> ET.Element:
    number, precision = _XDMF_TYPES[(dset.dtype.kind, dset.dtype.itemsize)]
    item = ET.SubElement(
        parent,
        "DataItem",
        Dimensions=" ".join(str(d) for d in dset.shape),
        NumberType=number,
        Precision=precision,
        Format="HDF",
    )
    item.text = f"{h5name}:/{dset.name.lstrip('/')}"
    return item


def _frame_slab(parent, h5name: str, dset: h5py.Dataset, t: int) -> ET.Element:
    """HyperSlab selecting frame t of a [T, N, ...] dataset."""
    shape = dset.shape
    rest = shape[1:]
    slab = ET.SubElement(
        parent, "DataItem", ItemType="HyperSlab", Dimensions=" ".join(str(d) for d in (1, *rest)), Type="HyperSlab"
    )
    rank = len(shape)
    sel = ET.SubElement(slab, "DataItem", Dimensions=f"3 {rank}", Format="XML")
    start = [t] + [0] * (rank - 1)
    stride = [1] * rank
    count = [1, *rest]
    sel.text = " ".join(str(v) for v in (*start, *stride, *count))
    _hdf_item(slab, h5name, dset)
    return slab


def write_xdmf(path_h5: str | os.PathLike, path_xdmf: str | os.PathLike | None = None) -> str:
    """Write an XDMF 3 index of a trajectory file; return its path.

    One Uniform grid per frame (Polyvertex topology, XYZ geometry from
    ``/position``) in a Temporal collection; point attributes ``radius``,
    ``type`` (static), ``velocity`` and ``active`` (per frame). HDF5 datasets are
    referenced by the HDF5 file's name relative to the XDMF file's folder, so
    the two files move together. Default ``path_xdmf``: beside the HDF5 file
    with the suffix ``.xdmf``.
    """
    path_h5 = os.fspath(path_h5)
    if path_xdmf is None:
        path_xdmf = os.path.splitext(path_h5)[0] + ".xdmf"
    path_xdmf = os.fspath(path_xdmf)
    h5name = os.path.relpath(os.path.abspath(path_h5), os.path.dirname(os.path.abspath(path_xdmf)))
    h5name = h5name.replace(os.sep, "/")

    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")
    series = ET.SubElement(domain, "Grid", Name="particles", GridType="Collection", CollectionType="Temporal")
    with h5py.File(path_h5, "r", swmr=True) as f:
        times = f["time"][()]
        n = int(f["radius"].shape[0])
        for t, time in enumerate(times):
            grid = ET.SubElement(series, "Grid", Name=f"frame_{t:06d}", GridType="Uniform")
            ET.SubElement(grid, "Time", Value=repr(float(time)))
            topo = ET.SubElement(
                grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n), NodesPerElement="1"
            )
            _hdf_item(topo, h5name, f["connectivity"])
            geom = ET.SubElement(grid, "Geometry", GeometryType="XYZ")
            _frame_slab(geom, h5name, f["position"], t)
            for name, kind in (("radius", "Scalar"), ("type", "Scalar")):
                att = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center="Node")
                _hdf_item(att, h5name, f[name])
            for name, kind in (("velocity", "Vector"), ("active", "Scalar")):
                att = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center="Node")
                _frame_slab(att, h5name, f[name], t)
    tree = ET.ElementTree(root)
    ET.indent(tree, space=" ")
    with open(path_xdmf, "wb") as fh:
        fh.write(b'<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n')
        tree.write(fh, encoding="utf-8", xml_declaration=False)
        fh.write(b"\n")
    return path_xdmf
