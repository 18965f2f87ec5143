"""Tests of experiments/liggghts_crosscheck.py (the LIGGGHTS vs jaxdem funnel cross-check).

Fast tests check what needs no LIGGGHTS: the generated input script, data file and
STL meshes match the jaxdem scene (particle count, radii, densities, positions,
time step, material values, contact model), the output parsers, and that the
script exits 0 with a clear message when LIGGGHTS is absent. The slow test runs
the short real comparison when ``liggghts`` is on PATH.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments" / "liggghts_crosscheck.py"


@pytest.fixture(scope="module")
def xc():
    spec = importlib.util.spec_from_file_location("liggghts_crosscheck", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["liggghts_crosscheck"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def scene(xc):
    return xc.build_scene(3, n_particles=120, duration_s=0.5, settle_s=0.1)


@pytest.fixture(scope="module")
def case(xc, scene, tmp_path_factory):
    folder = tmp_path_factory.mktemp("liggghts_case")
    files = xc.write_liggghts_case(scene, folder)
    return files


def _commands(text: str) -> list[list[str]]:
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(line.split())
    return out


def _fix(commands, name):
    return next(c for c in commands if c[0] == "fix" and c[1] == name)


def _floats(tokens):
    return np.array([float(t) for t in tokens])


def test_scene_is_the_matched_jaxdem_scene(xc, scene):
    from jaxdem.funnel.geometry import random_packing
    from jaxdem.walls.mesh_wall import MeshWall

    law = scene.prepared.sim.model.law
    assert (law.normal, law.rolling, law.rolling_radius) == ("hertz", "constant_torque", "effective")
    # LIGGGHTS' cdt (no static hold, no twisting resistance) and its Coulomb rule: the matched law by default
    assert (law.rolling_hold, law.rolling_twist, law.friction_rule) == (False, False, "liggghts")
    funnel = next(w for w in scene.prepared.sim.model.walls if w.name == "funnel")
    assert isinstance(funnel, MeshWall)  # the mesh funnel, as in LIGGGHTS, not the analytic cone
    v = scene.values
    assert np.all(np.asarray(v["pp_surface_energy"]) == 0) and np.all(np.asarray(v["pw_surface_energy"]) == 0)
    assert np.allclose(v["pp_restitution"], 0.1)
    assert scene.dt == scene.prepared.sim.model.dt
    # positions are jaxdem's seeded random fill of these radii
    expected, _ = random_packing(scene.geometry, scene.particles.radius, seed=3)
    np.testing.assert_allclose(scene.positions, expected)


def test_restitution_refused_below_liggghts_limit(xc):
    with pytest.raises(SystemExit, match="refused by LIGGGHTS"):
        xc.build_scene(0, n_particles=50, duration_s=0.5, restitution=0.02)


def test_input_script_matches_jaxdem(xc, scene, case):
    text = case["input"].read_text()
    assert "{{" not in text and "}}" not in text
    cmds = _commands(text)
    # time step and run lengths
    dt = float(next(c for c in cmds if c[0] == "timestep")[1])
    assert dt == pytest.approx(scene.dt, rel=1e-10)
    runs = [int(c[1]) for c in cmds if c[0] == "run"]
    assert runs == [scene.settle_steps, scene.main_steps]
    assert scene.settle_steps == round(0.1 / scene.dt) and scene.main_steps == round(0.5 / scene.dt)
    # contact model: Hertz-Mindlin + CDT rolling friction, no cohesion, for pairs and walls
    pair = " ".join(next(c for c in cmds if c[0] == "pair_style"))
    assert pair == "pair_style gran model hertz tangential history rolling_friction cdt"
    for name in ("walls", "plugwall"):
        fix = " ".join(_fix(cmds, name))
        assert "wall/gran model hertz tangential history rolling_friction cdt" in fix
    assert "cohesion" not in text.replace("no cohesion", "")
    assert "meshes funnel pad" in " ".join(_fix(cmds, "walls"))
    assert _fix(cmds, "plugwall")[-2:] == ["zplane", f"{scene.geometry.outlet_z_m:.10g}"]
    assert ["unfix", "plugwall"] in cmds
    # material values: types 1 (sawdust) and 2 (steel wall), from jaxdem's Params
    v = scene.values
    E = _floats(_fix(cmds, "m1")[6:])
    np.testing.assert_allclose(
        E,
        [
            2 * v["shear_modulus"][0] * (1 + v["poisson"][0]),
            2 * v["wall_shear_modulus"][0] * (1 + v["wall_poisson"][0]),
        ],
        rtol=1e-9,
    )
    np.testing.assert_allclose(_floats(_fix(cmds, "m2")[6:]), [v["poisson"][0], v["wall_poisson"][0]])
    for fix, key in (("m3", "restitution"), ("m4", "static_friction"), ("m5", "rolling_friction")):
        tokens = _fix(cmds, fix)
        assert tokens[5] == "peratomtypepair" and tokens[6] == "2"
        table = _floats(tokens[7:]).reshape(2, 2)
        assert table[0, 0] == pytest.approx(v[f"pp_{key}"][0][0])
        assert table[0, 1] == table[1, 0] == pytest.approx(v[f"pw_{key}"][0][0])
    assert _floats(_fix(cmds, "m3")[7:])[0] == pytest.approx(0.1)
    assert _floats(_fix(cmds, "m4")[7:]).tolist() == pytest.approx([0.76, 0.6, 0.6, 0.6])
    assert _floats(_fix(cmds, "m5")[7:])[:2].tolist() == pytest.approx([0.12, 0.1])
    # every mesh is read from a file that exists next to the input
    for c in cmds:
        if c[0] == "fix" and len(c) > 5 and c[3] == "mesh/surface":
            assert (case["input"].parent / c[5]).exists()


def test_data_file_matches_jaxdem_particles(xc, scene, case):
    lines = case["data"].read_text().splitlines()
    n = int(next(line.split()[0] for line in lines if line.endswith(" atoms")))
    n_types = int(next(line.split()[0] for line in lines if line.endswith("atom types")))
    p = scene.particles
    assert n == p.n == 120 and n_types == 2
    bounds = {}
    for axis in "xyz":
        lo, hi = next(line.split()[:2] for line in lines if line.endswith(f"{axis}lo {axis}hi"))
        bounds[axis] = (float(lo), float(hi))
    start = lines.index("Atoms") + 2
    rows = np.array([[float(t) for t in line.split()] for line in lines[start:] if line.strip()])
    assert rows.shape == (p.n, 7)  # id type diameter density x y z
    order = np.argsort(rows[:, 0])
    rows = rows[order]
    np.testing.assert_array_equal(rows[:, 0], np.arange(1, p.n + 1))
    np.testing.assert_array_equal(rows[:, 1], p.type_id + 1)
    np.testing.assert_allclose(rows[:, 2], 2 * p.radius, rtol=1e-11)
    np.testing.assert_allclose(rows[:, 3], np.asarray(p.density)[p.type_id], rtol=1e-11)
    np.testing.assert_allclose(rows[:, 4:7], scene.positions, rtol=1e-11, atol=1e-15)
    # particle masses LIGGGHTS derives (density x volume) are jaxdem's
    np.testing.assert_allclose(rows[:, 3] * np.pi / 6 * rows[:, 2] ** 3, p.mass(), rtol=1e-10)
    for k, axis in enumerate("xyz"):
        assert np.all((rows[:, 4 + k] > bounds[axis][0]) & (rows[:, 4 + k] < bounds[axis][1]))
    # jaxdem removes particles 2 r_max below the pad; LIGGGHTS loses them at zlo (boundary f)
    assert bounds["z"][0] == pytest.approx(scene.geometry.pad_z_m - 2 * p.radius.max())
    assert "boundary        m m f" in case["input"].read_text()


def test_stl_files_are_ascii_and_the_jaxdem_meshes(xc, scene, case):
    g = scene.geometry
    for name, mesh in (("funnel", g.funnel_mesh()), ("pad", g.pad_mesh()), ("plug", g.plug_mesh())):
        text = case[name].read_text()
        assert text.startswith(f"solid {name}") and text.rstrip().endswith(f"endsolid {name}")
        verts = np.array(
            [[float(x) for x in line.split()[1:]] for line in text.splitlines() if line.strip().startswith("vertex")]
        ).reshape(-1, 3, 3)
        assert verts.shape[0] == len(mesh.faces)
        np.testing.assert_allclose(verts, mesh.vertices[mesh.faces], atol=1e-7)  # float32 STL of export_stl


def test_type_table_and_render(xc, scene):
    t = xc.type_table(scene.values, "restitution")
    assert t.shape == (2, 2) and np.allclose(t, t.T)
    assert xc.render_template("a {{x}} b", {"x": "1"}) == "a 1 b"
    with pytest.raises(KeyError):
        xc.render_template("a {{y}}", {"x": "1"})


def test_parsers(xc, scene, tmp_path):
    n = scene.particles.n
    dump = tmp_path / "final.dump"
    rows = [f"{i} 1 {scene.particles.radius[i - 1]:.12g} 1.0 0.01 0.02 {0.003 * i} 0 0 0 0 0 1" for i in (3, 1)]
    dump.write_text(
        "ITEM: TIMESTEP\n1234\nITEM: NUMBER OF ATOMS\n2\nITEM: BOX BOUNDS mm mm ff\n0 1\n0 1\n0 1\n"
        "ITEM: ATOMS id type radius mass x y z vx vy vz omegax omegay omegaz \n" + "\n".join(rows) + "\n"
    )
    d = xc.read_dump(dump, n)
    assert d["step"] == 1234 and d["active"].sum() == 2 and d["active"][0] and d["active"][2]
    assert d["position"][2, 2] == pytest.approx(0.009) and np.isnan(d["position"][1]).all()
    assert d["angular_velocity"][0, 2] == 1.0
    rec = tmp_path / "discharge.txt"
    total = scene.particles.mass().sum()
    s0 = scene.settle_steps
    rec.write_text(
        f"step mass_above_outlet atoms\n{s0} {total} {n}\n{s0 + 10} {0.5 * total} {n}\n{s0 + 20} {0.0} {n - 1}\n"
    )
    r = xc.read_discharge(rec, scene)
    assert r["time_s"] == pytest.approx([10 * scene.dt, 20 * scene.dt])  # t = 0 (release) row dropped
    assert r["fraction_in_funnel"] == pytest.approx([0.5, 0.0]) and r["atoms"] == [n, n - 1]
    # same interpolation as jaxdem's experiment
    from jaxdem.funnel.experiment import _discharge_time

    times, fr = [0.1, 0.2, 0.3, 0.4], [0.8, 0.3, 0.005, 0.0]
    assert xc.discharge_time(times, fr) == pytest.approx(_discharge_time(times, fr))
    assert xc.discharge_time(times, [0.9] * 4) is None
    assert xc.loop_times("Loop time of 1.5 on 1 procs\nx\nLoop time of 2.25 on 1 procs") == [1.5, 2.25]


def test_cpu_clock_and_phase_times(xc, scene):
    """LIGGGHTS' thermo CPU column becomes the cumulative clock jaxdem records, and the phases split
    it exactly (settle + discharge + heap = the run's loop time; interpolation is linear)."""
    s0, dt = scene.settle_steps, scene.dt
    log = (
        "Step Atoms KinEng CPU \n       0     120  0  0 \n"
        f"   {s0}   120  1e-06  2.0 \nLoop time of 2.0 on 1 procs for {s0} steps\n\nunfix plugwall\n"
        "Step Atoms KinEng CPU \n"
        f"   {s0}   120  1e-06  0 \n   {s0 + 100}   120  0.01  1.5 \n   {s0 + 200}   119  0.002  3.5 \n"
        "Loop time of 3.5 on 1 procs for 200 steps\n"
    )
    rec = xc.thermo_cpu(log, scene)
    assert rec["settle_wall_time_s"] == 2.0
    assert rec["time_s"] == pytest.approx([100 * dt, 200 * dt])  # the release row (CPU 0) dropped
    assert rec["wall_clock_s"] == pytest.approx([3.5, 5.5])
    ph = xc.phase_times(rec, 50 * dt, 5.5)  # halfway to the first row: 2.0 + 0.75
    assert ph == pytest.approx({"settle": 2.0, "discharge": 0.75, "heap": 2.75})
    assert sum(ph.values()) == pytest.approx(5.5)
    assert xc.phase_times({"time_s": [0.1], "wall_clock_s": [None], "settle_wall_time_s": 1.0}, 0.05, 2.0) is None
    assert xc.thermo_cpu("no thermo output", scene)["time_s"] == []
    runs = {
        "liggghts": [{"discharge_time_s": 50 * dt, "cpu_record": rec, "loop_time_s": 5.5}],
        "jaxdem": [
            {
                "discharge_time_s": 40 * dt,
                "record": {"time_s": [100 * dt], "wall_clock_s": [30.0], "settle_wall_time_s": 10.0},
                "wall_time_s": 50.0,
            }
        ],
    }
    xc.add_phase_times(runs)  # one boundary for both: the later discharge (LIGGGHTS' here)
    assert runs["jaxdem"][0]["phases"] == pytest.approx({"settle": 10.0, "discharge": 10.0, "heap": 30.0})
    assert runs["jaxdem"][0]["compile_phases"] is None  # a record without the compile clock
    table = xc.format_phases(runs)
    assert "discharge" in table and "0.075" in table  # 0.75 s against 10 s
    assert "compiling" not in table
    # with jaxdem's compile clock: split the same way, printed as a column
    runs["jaxdem"][0]["record"].update(compile_clock_s=[9.0], settle_compile_s=6.0)
    runs["jaxdem"][0]["compile_time_s"] = 9.5
    xc.add_phase_times(runs)
    assert runs["jaxdem"][0]["compile_phases"] == pytest.approx({"settle": 6.0, "discharge": 1.5, "heap": 2.0})
    table = xc.format_phases(runs)
    assert "jaxdem compiling" in table and table.splitlines()[-1].split()[-1] == "2.0"


def test_summary_and_table(xc):
    runs = {
        "liggghts": [
            {"heap_height_m": 0.05, "aor_formula_deg": 30.0, "wall_time_s": 10.0, "discharge_time_s": None},
            {"heap_height_m": 0.06, "aor_formula_deg": 32.0, "wall_time_s": 12.0, "discharge_time_s": 1.0},
        ],
        "jaxdem": [{"heap_height_m": 0.055, "aor_formula_deg": 31.0, "wall_time_s": 5.5}],
    }
    s = xc.summarize(runs)
    assert s["liggghts"]["aor_formula_deg"]["mean"] == pytest.approx(31.0)
    assert s["liggghts"]["aor_formula_deg"]["std"] == pytest.approx(np.sqrt(2.0))
    assert s["liggghts"]["discharge_time_s"]["n"] == 1
    assert s["wall_time_ratio_liggghts_over_jaxdem"] == pytest.approx(2.0)
    table = xc.format_table(s)
    assert "AoR formula" in table and "wall-time ratio" in table and "n/a" in table


def _env_without_liggghts(tmp_path):
    env = dict(os.environ)
    env.pop("LIGGGHTS_BINARY", None)
    env["PATH"] = str(tmp_path)  # nothing there; the script is started with the full python path
    return env


def test_exits_zero_with_message_without_liggghts(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--seeds", "1", "--out", str(tmp_path / "out")],
        env=_env_without_liggghts(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "LIGGGHTS not found" in proc.stdout and "--jaxdem-only" in proc.stdout
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--liggghts-only", "--out", str(tmp_path / "out")],
        env=_env_without_liggghts(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and "LIGGGHTS not found" in proc.stdout


def test_binary_lookup(xc, monkeypatch, tmp_path):
    monkeypatch.setenv("LIGGGHTS_BINARY", str(tmp_path / "no_such_binary"))
    assert xc.find_liggghts() is None
    fake = tmp_path / "lmp_auto"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    monkeypatch.delenv("LIGGGHTS_BINARY")
    monkeypatch.setenv("PATH", str(tmp_path))
    assert xc.find_liggghts() == str(fake)


def test_write_only_cli(tmp_path):
    out = tmp_path / "w"
    proc = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--write-only",
            "--particles",
            "80",
            "--duration",
            "0.5",
            "--seeds",
            "2",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    for seed in (0, 1):
        assert (out / "liggghts" / f"seed{seed}" / "in.funnel").exists()
    data = json.loads((out / "crosscheck.json").read_text())
    assert [s["seed"] for s in data["scenes"]] == [0, 1]
    assert re.search(r"wrote .*in\.funnel", proc.stdout)


@pytest.mark.slow
@pytest.mark.skipif(
    shutil.which("liggghts") is None and shutil.which("lmp_auto") is None,
    reason="LIGGGHTS (Debian package 'liggghts') is not installed",
)
def test_short_real_comparison(tmp_path):
    out = tmp_path / "xc"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--particles", "300", "--duration", "0.8", "--seeds", "1", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=3600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    data = json.loads((out / "crosscheck.json").read_text())
    assert data["complete"]
    for code in ("liggghts", "jaxdem"):
        (member,) = data["runs"][code]
        assert member["n_on_pad"] > 0 and np.isfinite(member["aor_formula_deg"])
        assert member["wall_time_s"] > 0
    checks = data["runs"]["liggghts"][0]["checks"]
    assert checks["final_step"] == checks["expected_final_step"]
    assert checks["max_rel_radius_diff"] < 1e-9 and checks["max_rel_mass_diff"] < 1e-9
    assert data["summary"]["wall_time_ratio_liggghts_over_jaxdem"] > 0
    assert "wall-time ratio" in proc.stdout
    for code in ("liggghts", "jaxdem"):  # both clocks recorded: each run's phases add up to its time
        phases = data["runs"][code][0]["phases"]
        total = data["runs"][code][0]["loop_time_s" if code == "liggghts" else "wall_time_s"]
        assert all(v > 0 for v in phases.values()) and sum(phases.values()) == pytest.approx(total)
    assert "wall time per phase" in proc.stdout
    compiling = data["runs"]["jaxdem"][0]["compile_phases"]  # the part of each phase spent compiling
    assert all(0 <= compiling[k] <= data["runs"]["jaxdem"][0]["phases"][k] for k in compiling)
    assert "jaxdem compiling" in proc.stdout and data["compilation_cache"]  # the suite's cache folder
