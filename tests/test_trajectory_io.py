"""Trajectory files: HDF5 frames, crash safety, and the XDMF index ParaView reads."""

from __future__ import annotations

import os
import subprocess
import sys
from xml.etree import ElementTree as ET

import h5py
import numpy as np
import pytest

from jaxdem.errors import ParameterError
from jaxdem.io.trajectory import TrajectoryWriter, read_trajectory, write_xdmf

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N, T = 11, 5


def _write(path):
    rng = np.random.default_rng(0)
    frames = []
    attrs = {"seed": 3, "version": "0.1", "params": {"mu": 0.6, "e": [0.1, 0.2]}, "dt": 1e-5}
    with TrajectoryWriter(path, N, attrs, radius=np.full(N, 0.003), particle_type=np.arange(N) % 2) as w:
        for t in range(T):
            frame = (0.1 * t, rng.random((N, 3)), rng.random((N, 3)), np.arange(N) >= t)
            w.write_frame(*frame)
            frames.append(frame)
    return frames, attrs


def test_frames_round_trip(tmp_path):
    path = tmp_path / "run.h5"
    frames, attrs = _write(path)
    with h5py.File(path, "r") as f:
        assert f["time"].shape == (T,)
        assert f["position"].shape == (T, N, 3) and f["position"].dtype == np.float32
        assert f["velocity"].shape == (T, N, 3)
        assert f["active"].shape == (T, N)
        assert f["radius"].shape == (N,) and f["type"].shape == (N,)
        assert f["position"].maxshape == (None, N, 3) and f["position"].chunks == (1, N, 3)
    data = read_trajectory(path)
    # float32 storage: positions equal to float32 rounding (rel 1e-7)
    np.testing.assert_allclose(data["position"], [fr[1] for fr in frames], rtol=1e-7)
    np.testing.assert_allclose(data["time"], [fr[0] for fr in frames], rtol=0, atol=0)
    np.testing.assert_array_equal(data["active"], [fr[3] for fr in frames])
    assert data["attrs"]["params"] == attrs["params"]  # nested -> JSON -> back
    assert data["attrs"]["version"] == "0.1" and data["attrs"]["seed"] == 3  # plain values untouched


def test_resuming_keeps_the_frames_up_to_the_checkpoint(tmp_path):
    """A run resumed from a checkpoint at t = 0.2 s continues its file: frames 0, 0.1, 0.2 are kept
    (bit-identical), 0.3 and 0.4 (written after the checkpoint, written again by the resumed run)
    are dropped; a file of another particle count is replaced, not appended to."""
    path = tmp_path / "run.h5"
    frames, attrs = _write(path)
    with TrajectoryWriter(path, N, attrs, radius=np.full(N, 0.003)) as w:
        pass  # a plain open starts a new file
    assert read_trajectory(path)["time"].shape == (0,)
    frames, attrs = _write(path)
    w = TrajectoryWriter(path, N, attrs, radius=np.full(N, 0.003))
    w.open(resume_after=0.2)
    assert w.n_frames == 3
    w.write_frame(0.3, np.zeros((N, 3)))
    w.close()
    data = read_trajectory(path)
    np.testing.assert_array_equal(data["time"], [0.0, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(data["position"][:3], np.float32([fr[1] for fr in frames[:3]]))
    np.testing.assert_array_equal(data["position"][3], 0.0)
    assert data["attrs"]["params"] == attrs["params"]
    other = TrajectoryWriter(path, N + 1, attrs)
    other.open(resume_after=0.2)
    other.close()
    assert read_trajectory(path)["position"].shape == (0, N + 1, 3)


def test_xdmf_references_existing_datasets(tmp_path):
    path = tmp_path / "run.h5"
    frames, _ = _write(path)
    xdmf = write_xdmf(path)
    assert os.path.dirname(xdmf) == str(tmp_path)
    root = ET.parse(xdmf).getroot()
    assert root.tag == "Xdmf" and root.get("Version") == "3.0"
    series = root.find("Domain/Grid")
    assert series.get("CollectionType") == "Temporal"
    grids = series.findall("Grid")
    assert len(grids) == T
    np.testing.assert_allclose([float(g.find("Time").get("Value")) for g in grids], [fr[0] for fr in frames])
    n_refs = 0
    with h5py.File(path, "r") as f:
        for item in root.iter("DataItem"):
            if item.get("Format") != "HDF":
                continue
            fname, dset = item.text.strip().split(":")
            assert fname == "run.h5"  # relative, so the pair of files can move together
            assert dset in f, dset
            assert tuple(int(d) for d in item.get("Dimensions").split()) == f[dset].shape
            n_refs += 1
    assert n_refs == T * 6  # connectivity, position, radius, type, velocity, active
    for grid in grids:
        names = {a.get("Name") for a in grid.findall("Attribute")}
        assert {"radius", "velocity", "active", "type"} <= names
        assert grid.find("Topology").get("TopologyType") == "Polyvertex"


def _crash_a_writer(path):
    """A writer process that appends frames at t = 0, 0.5, 1.0 (positions 0, 1, 2) and dies
    without closing the file."""
    code = (
        "import os, numpy as np\n"
        "from jaxdem.io.trajectory import TrajectoryWriter\n"
        f"w = TrajectoryWriter({str(path)!r}, 4, {{'seed': 1}})\n"
        "w.open()\n"
        "for t in range(3):\n"
        "    w.write_frame(t * 0.5, np.full((4, 3), t, float))\n"
        "os._exit(1)  # die without closing the file\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=False, timeout=60)


def test_a_crashed_writer_loses_no_written_frame(tmp_path):
    path = tmp_path / "crash.h5"
    _crash_a_writer(path)
    data = read_trajectory(path)
    assert data["position"].shape == (3, 4, 3)
    np.testing.assert_array_equal(data["position"][2], np.full((4, 3), 2.0, np.float32))


def test_resuming_after_a_crashed_writer_keeps_its_frames(tmp_path):
    """A writer that died with the file open (SWMR write flag left set, so HDF5 refuses to open it
    for writing) is resumed all the same: the frames up to the checkpoint are copied into a fresh
    file and the run appends after them."""
    path = tmp_path / "crash.h5"
    _crash_a_writer(path)
    w = TrajectoryWriter(path, 4, {"seed": 1})
    w.open(resume_after=0.5)  # the checkpoint was at t = 0.5: frames 0 and 0.5 are kept
    w.write_frame(1.0, np.full((4, 3), 9.0))
    w.close()
    data = read_trajectory(path)
    np.testing.assert_array_equal(data["time"], [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(data["position"][1], np.full((4, 3), 1.0, np.float32))
    np.testing.assert_array_equal(data["position"][2], np.full((4, 3), 9.0, np.float32))
    assert not os.path.exists(str(path) + ".crashed")


def test_bad_input(tmp_path):
    with pytest.raises(ParameterError, match="n_particles"):
        TrajectoryWriter(tmp_path / "a.h5", 0)
    with pytest.raises(ParameterError, match="radius"):
        TrajectoryWriter(tmp_path / "a.h5", 3, radius=np.ones(2))
    with pytest.raises(ParameterError, match="reserved"):
        TrajectoryWriter(tmp_path / "a.h5", 3, {"format": "x"})
    with TrajectoryWriter(tmp_path / "a.h5", 3) as w:
        with pytest.raises(ParameterError, match="position"):
            w.write_frame(0.0, np.zeros((2, 3)))
