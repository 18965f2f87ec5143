"""Cross-check of the fixed-funnel angle-of-repose scene: LIGGGHTS 3.8 against jaxdem.

The same scene runs in both codes, for several fill seeds:

* the same STL meshes (funnel, plug, pad: ``FunnelGeometry.export_stl``, written
  as ASCII STL, which LIGGGHTS needs) -- jaxdem uses the funnel *mesh* too
  (``build_model(..., use_mesh=True)``), not its analytic cone, unless
  ``--jaxdem-funnel analytic`` is given: the exact cone instead of the 48-gon
  (0.2 % narrower across its flats, 0.05 mm at the outlet), 3x faster in
  jaxdem because its mesh contacts need 16 slots per particle at the outlet
  ring (measured at 1946 particles: 2.7 ms of a 3.5 ms step on the mesh, the
  whole analytic step about 1.3 ms);
* the same particles: radii and densities from ``jaxdem.materials.particle_set``
  (as ``jaxdem.funnel.experiment.prepare`` makes them), the positions of
  jaxdem's seeded random fill, written to a LIGGGHTS ``read_data`` file;
* the same contact law: Hertz-Mindlin (no slip) with constant-torque rolling
  friction and no cohesion (surface energy 0 particle-particle and
  particle-wall). LIGGGHTS' ``cdt`` model multiplies the rolling torque by
  R* (half EDEM's lever arm for equal spheres), so jaxdem runs with
  ``ContactLaw(rolling_radius="effective")`` here. Since session 19 jaxdem also
  runs LIGGGHTS' form of the torque and of the Coulomb limit by default
  (``--rolling-variant liggghts --friction-rule liggghts``, below);
* the same time step (jaxdem's ``sim.model.dt``), settling time with the plug
  closed, release by removing the plug, and total simulated time;
* the same measurement: ``jaxdem.funnel.measure.heap_metrics`` on the final
  positions of both codes (LIGGGHTS: its final dump).

Differences between the two codes' contact laws, now switchable in jaxdem
(session 19; ``ContactLaw`` fields in brackets). They were the cause of the
session-17 gap (jaxdem's own law: heap +17 %, formula +2.75°, 11 % more particles
on the pad; the matched law: +5.7 %, +0.91°, +0.2 %, docs/liggghts_crosscheck.md):

* ``--rolling-variant``: LIGGGHTS' ``cdt`` is the plain torque -mu_r F_n R* w/|w|
  with the component along the contact normal removed (no resistance to
  twisting) and no cap (``rolling_hold=False, rolling_twist=False``: ``liggghts``,
  the default here); jaxdem's own constant torque acts on the whole relative
  spin and is capped at I|w|/dt, so a particle at rest stays at rest
  (``jaxdem``). Resting LIGGGHTS particles keep spinning about the vertical.
* ``--friction-rule``: LIGGGHTS' Coulomb limit is mu_s |F_n| with the normal
  damping included, compared with the tangential spring force alone
  (``friction_rule="liggghts"``, the default here); jaxdem's own uses the
  elastic Hertz load and spring + damping (``elastic_load``).

Differences that remain, and cannot be removed:

* LIGGGHTS 3.8 takes only one mesh ``wall/gran`` fix, so the plug is a primitive
  plane in the outlet plane (removed at release); jaxdem's plug is a disc there.
  The pad is the 48-gon pad.stl in LIGGGHTS and an analytic disc in jaxdem.
* LIGGGHTS needs ``hard_particles yes`` for the steel wall (E > 1e9 Pa).

LIGGGHTS refuses a coefficient of restitution <= 0.05, so the matched scene uses
e = 0.1 particle-particle by default (``--restitution``) in both codes; all
other values are the material's best fit (sawdust F5) and the paper's steel
wall values.

Usage::

    .venv/bin/python experiments/liggghts_crosscheck.py --seeds 3 --out runs/liggghts_crosscheck
    .venv/bin/python experiments/liggghts_crosscheck.py --particles 300 --duration 0.8 --seeds 1
    .venv/bin/python experiments/liggghts_crosscheck.py --jaxdem-only      # no LIGGGHTS needed
    .venv/bin/python experiments/liggghts_crosscheck.py --write-only       # LIGGGHTS inputs only

The script installs nothing. LIGGGHTS is looked up as ``$LIGGGHTS_BINARY``,
``liggghts`` or ``lmp_auto`` on PATH (Debian package ``liggghts``). Without it
the script says so and exits 0 (``--jaxdem-only`` runs the jaxdem side alone).
It writes ``crosscheck.json`` (every number) under ``--out`` and prints a table:
heap height, formula AoR atan(H / (d/2)), image-style AoR, discharge time and
wall time per code (mean and std over seeds), and the wall-time ratio.
LIGGGHTS runs serially (one process, one core); jaxdem runs one seed at a time
on whatever JAX device is default, and its wall time includes compilation. The
jaxdem side keeps XLA's persistent compilation cache as the ``jaxdem`` commands
do (:mod:`jaxdem.compile_cache`): with a fresh cache the first seed compiles
every program and later seeds read back the ones they share with it;
``JAXDEM_COMPILATION_CACHE=off`` compiles everything in every run. The phase
table prints how much of each phase jaxdem spent tracing and compiling.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TEMPLATE = HERE / "liggghts" / "in.funnel.template"
BINARY_NAMES = ("liggghts", "lmp_auto")
BINARY_ENV = "LIGGGHTS_BINARY"
DEFAULT_MATERIAL = "sawdust"
DEFAULT_RESTITUTION = 0.1  # LIGGGHTS refuses e <= 0.05 (sawdust F5 has 0.02)
# initial candidate triangles per particle on the funnel mesh (build_model's default): a particle of the
# 1946-particle fill had at most 5 within reach (session 23), 16 slots cost 10 % more per step than 8, and
# a particle with more doubles them (WALL_OVERFLOW; one recompile)
MESH_CAPACITY = 8
DISCHARGED_FRACTION = 0.01  # as jaxdem.funnel.experiment: mass fraction left above the outlet
NOT_FOUND_MESSAGE = (
    "LIGGGHTS not found: looked for ${env} and for {names} on PATH. Install the Debian package "
    "'liggghts' (apt-get install liggghts) to run the comparison, or pass --jaxdem-only to run "
    "only the jaxdem side."
)
METRICS = (  # (key, label, unit factor, unit)
    ("heap_height_m", "heap height", 1e3, "mm"),
    ("aor_formula_deg", "AoR formula atan(H/(d/2))", 1.0, "deg"),
    ("aor_image_deg", "AoR image", 1.0, "deg"),
    ("discharge_time_s", "discharge time", 1.0, "s"),
    ("n_on_pad", "particles on pad", 1.0, ""),
    ("n_lost", "particles lost", 1.0, ""),
    ("kinetic_energy_ratio", "KE / (m g d) at end", 1.0, ""),
    ("wall_time_s", "wall time", 1.0, "s"),
)


# ----------------------------------------------------------------- LIGGGHTS
def find_liggghts() -> str | None:
    """Path of the LIGGGHTS binary, or None: ``$LIGGGHTS_BINARY``, then ``liggghts``, ``lmp_auto`` on PATH."""
    env = os.environ.get(BINARY_ENV)
    if env:
        found = shutil.which(env)
        return found if found else None
    for name in BINARY_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


def not_found_message() -> str:
    return NOT_FOUND_MESSAGE.replace("{env}", BINARY_ENV).replace("{names}", " or ".join(BINARY_NAMES))


# -------------------------------------------------------------------- scene
@dataclasses.dataclass
class Scene:
    """One seed of the matched scene: everything both codes need."""

    seed: int
    config: object  # jaxdem AorConfig
    prepared: object  # jaxdem PreparedRun with the matched model (mesh funnel, Hertz, CDT with R*)
    values: dict  # the contact values actually used (SI), read back from the jaxdem Params
    dt: float
    settle_steps: int
    main_steps: int
    record_every: int

    @property
    def geometry(self):
        return self.config.geometry

    @property
    def particles(self):
        return self.prepared.particles

    @property
    def positions(self) -> np.ndarray:
        return np.asarray(self.prepared.positions[0], float)


def member_params(restitution: float) -> dict:
    """Parameter overrides of the matched scene: restitution >= 0.1, no cohesion anywhere."""
    return {"restitution": float(restitution), "surface_energy": 0.0, "wall_surface_energy": 0.0}


def build_scene(
    seed: int,
    *,
    material: str = DEFAULT_MATERIAL,
    n_particles: int | None = None,
    duration_s: float = 6.0,
    settle_s: float = 0.3,
    restitution: float = DEFAULT_RESTITUTION,
    normal: str = "hertz",
    rolling_radius: str = "effective",
    rolling_variant: str = "liggghts",
    friction_rule: str = "liggghts",
    dtype: str = "float32",
    record_s: float = 0.02,
    mesh_capacity: int = MESH_CAPACITY,
    jaxdem_funnel: str = "mesh",
) -> Scene:
    """jaxdem's prepared run for one seed, with the model rebuilt for the cross-check."""
    from jaxdem import rungs
    from jaxdem.contact.law import ContactLaw
    from jaxdem.funnel.experiment import AorConfig, PreparedRun, fill_top_rung, prepare
    from jaxdem.funnel.scene import build_model
    from jaxdem.simulation import Simulation

    if restitution <= 0.05:
        raise SystemExit(f"restitution {restitution} is refused by LIGGGHTS (needs > 0.05); use e.g. 0.1")
    config = AorConfig(
        material=material,
        members=[{"label": f"seed{seed}", "params": member_params(restitution), "seed": int(seed)}],
        n_particles=n_particles,
        duration_s=duration_s,
        settle_s=settle_s,
        dtype=dtype,
        rolling="constant_torque",
        chunk_s=record_s,
    )
    base = prepare(config)
    particles = base.particles
    dt = float(base.sim.model.dt)
    fill_top = fill_top_rung(config.geometry, max(f["fill_top_z_m"] for f in base.fill_info))
    cdt = rolling_variant == "liggghts"
    law = ContactLaw(
        normal=normal,
        rolling="constant_torque",
        rolling_radius=rolling_radius,
        rolling_hold=not cdt,
        rolling_twist=not cdt,
        friction_rule=friction_rule,
    )
    model = build_model(
        config.geometry,
        rungs.length_up(float(particles.radius.max())),  # as prepare() does
        dt,
        fill_top_z=fill_top,
        law=law,
        attraction_margin=base.sim.model.attraction_margin,
        dtype=dtype,
        use_mesh=jaxdem_funnel == "mesh",
        mesh_capacity=mesh_capacity,
    )
    sim = Simulation(model, particles.radius, particles.type_id, n_types=len(particles.type_names))
    sim.check_params(base.params)
    prepared = PreparedRun(config, particles, sim, base.params, base.positions, base.warnings, base.fill_info)
    return Scene(
        seed=int(seed),
        config=config,
        prepared=prepared,
        values=contact_values(base.params),
        dt=dt,
        settle_steps=int(round(settle_s / dt)),
        main_steps=int(round(duration_s / dt)),
        record_every=max(1, int(round(record_s / dt))),
    )


def contact_values(params) -> dict:
    """Contact values of member 0 as plain lists (types x types, types x walls)."""

    def arr(x):
        a = np.asarray(x, float)
        return a[0] if a.ndim and a.shape[0] == 1 else a

    p, w = params.particles, params.walls
    out = {
        "shear_modulus": arr(p.shear_modulus).reshape(-1).tolist(),
        "poisson": arr(p.poisson).reshape(-1).tolist(),
        "density": arr(p.density).reshape(-1).tolist(),
        "wall_shear_modulus": arr(w.shear_modulus).reshape(-1).tolist(),
        "wall_poisson": arr(w.poisson).reshape(-1).tolist(),
    }
    T = len(out["shear_modulus"])
    for name in ("restitution", "static_friction", "rolling_friction", "surface_energy"):
        out[f"pp_{name}"] = arr(getattr(params.pp, name)).reshape(T, T).tolist()
        out[f"pw_{name}"] = arr(getattr(params.pw, name)).reshape(T, -1).tolist()
    return out


def youngs(shear_modulus: float, poisson: float) -> float:
    return 2.0 * shear_modulus * (1.0 + poisson)


def type_table(values: dict, name: str) -> np.ndarray:
    """(T+1) x (T+1) LIGGGHTS pair table: particle types 1..T and the wall type T+1 (wall 0 of jaxdem)."""
    pp = np.asarray(values[f"pp_{name}"], float)
    pw = np.asarray(values[f"pw_{name}"], float)[:, 0]
    T = pp.shape[0]
    table = np.zeros((T + 1, T + 1))
    table[:T, :T] = pp
    table[:T, T] = table[T, :T] = pw
    table[T, T] = pw.max()  # wall-wall: never used, but LIGGGHTS wants a valid value
    return table


def _fmt(x: float) -> str:
    return f"{float(x):.10g}"


# ------------------------------------------------------------ LIGGGHTS case
def write_ascii_stl(mesh, path: Path, name: str) -> None:
    """ASCII STL (LIGGGHTS reads ASCII STL only; trimesh writes binary by default)."""
    tri = np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)]
    normals = np.asarray(mesh.face_normals, float)
    lines = [f"solid {name}"]
    for n, t in zip(normals, tri, strict=True):
        lines.append(f"  facet normal {n[0]:.9e} {n[1]:.9e} {n[2]:.9e}")
        lines.append("    outer loop")
        lines.extend(f"      vertex {v[0]:.9e} {v[1]:.9e} {v[2]:.9e}" for v in t)
        lines.append("    endloop")
        lines.append("  endfacet")
    lines.append(f"endsolid {name}")
    path.write_text("\n".join(lines) + "\n")


def export_meshes(geometry, folder: Path) -> dict:
    """jaxdem's export_stl (funnel.stl, plug.stl, pad.stl), rewritten as ASCII STL with the same triangles."""
    import trimesh

    paths = geometry.export_stl(folder)
    for name, path in paths.items():
        mesh = trimesh.load(path, force="mesh", process=False)
        write_ascii_stl(mesh, Path(path), name)
    return {k: Path(v) for k, v in paths.items()}


def box_bounds(scene: Scene) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    g = scene.geometry
    r_max = float(scene.particles.radius.max())
    half = max(g.top_radius_m, g.pad_radius_m) + 4.0 * r_max
    fill_top = max(f["fill_top_z_m"] for f in scene.prepared.fill_info)
    zlo = g.pad_z_m - 2.0 * r_max  # as jaxdem's remove_below_z
    zhi = max(fill_top, g.top_z_m) + 4.0 * r_max
    return (-half, half), (-half, half), (zlo, zhi)


def write_data_file(scene: Scene, path: Path) -> None:
    """LIGGGHTS data file, atom style granular/sphere: id type diameter density x y z."""
    p = scene.particles
    T = len(p.type_names)
    (xlo, xhi), (ylo, yhi), (zlo, zhi) = box_bounds(scene)
    rho = np.asarray(p.density)[p.type_id]
    lines = [
        f"LIGGGHTS data file: jaxdem fixed-funnel fill, material {scene.config.material}, seed {scene.seed}",
        "",
        f"{p.n} atoms",
        f"{T + 1} atom types",
        "",
        f"{_fmt(xlo)} {_fmt(xhi)} xlo xhi",
        f"{_fmt(ylo)} {_fmt(yhi)} ylo yhi",
        f"{_fmt(zlo)} {_fmt(zhi)} zlo zhi",
        "",
        "Atoms",
        "",
    ]
    for i, (x, r, t, d) in enumerate(zip(scene.positions, p.radius, p.type_id, rho, strict=True)):
        lines.append(f"{i + 1} {int(t) + 1} {2.0 * r:.12e} {d:.12e} {x[0]:.12e} {x[1]:.12e} {x[2]:.12e}")
    path.write_text("\n".join(lines) + "\n")


def template_fields(scene: Scene, files: dict) -> dict:
    v = scene.values
    T = len(v["shear_modulus"])
    E = [youngs(G, nu) for G, nu in zip(v["shear_modulus"], v["poisson"], strict=True)]
    E.append(youngs(v["wall_shear_modulus"][0], v["wall_poisson"][0]))
    nu = list(v["poisson"]) + [v["wall_poisson"][0]]

    def flat(name):
        return " ".join(_fmt(x) for x in type_table(v, name).reshape(-1))

    r_max = float(scene.particles.radius.max())
    return {
        "data_file": files["data"].name,
        "funnel_stl": files["funnel"].name,
        "pad_stl": files["pad"].name,
        "plug_stl": files["plug"].name,
        "dump_file": files["dump"].name,
        "discharge_file": files["discharge"].name,
        "n_particle_types": str(T),
        "n_types": str(T + 1),
        "wall_type": str(T + 1),
        "youngs_modulus": " ".join(_fmt(x) for x in E),
        "poisson": " ".join(_fmt(x) for x in nu),
        "restitution": flat("restitution"),
        "friction": flat("static_friction"),
        "rolling_friction": flat("rolling_friction"),
        "dt": f"{scene.dt:.12e}",
        "neighbor_skin": _fmt(r_max),
        "outlet_z": _fmt(scene.geometry.outlet_z_m),
        "settle_steps": str(scene.settle_steps),
        "main_steps": str(scene.main_steps),
        "record_every": str(scene.record_every),
        # CPU time at every recorded chunk of jaxdem's (0.02 s): the per-phase wall times (phase_times)
        "thermo_every": str(scene.record_every),
    }


def render_template(text: str, fields: dict) -> str:
    out = re.sub(r"\{\{(\w+)\}\}", lambda m: fields[m.group(1)], text)
    left = re.findall(r"\{\{\w+\}\}", out)
    if left:
        raise KeyError(f"unfilled template fields: {sorted(set(left))}")
    return out


def write_liggghts_case(scene: Scene, folder: Path) -> dict:
    """STL meshes, data file and input script of one seed; returns the file paths."""
    folder.mkdir(parents=True, exist_ok=True)
    files = export_meshes(scene.geometry, folder)
    files.update(
        data=folder / "particles.data",
        input=folder / "in.funnel",
        dump=folder / "final.dump",
        discharge=folder / "discharge.txt",
        log=folder / "log.liggghts",
    )
    write_data_file(scene, files["data"])
    files["input"].write_text(render_template(TEMPLATE.read_text(), template_fields(scene, files)))
    return files


# ------------------------------------------------------- LIGGGHTS run/parse
def read_dump(path: Path, n: int) -> dict:
    """Final LIGGGHTS custom dump -> arrays in the order of the jaxdem particles (missing = lost)."""
    lines = path.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("ITEM: ATOMS"))
    cols = lines[k].split()[2:]
    data = np.array([[float(x) for x in line.split()] for line in lines[k + 1 :] if line.strip()], float)
    data = data.reshape(-1, len(cols))
    col = {c: data[:, j] for j, c in enumerate(cols)}
    idx = col["id"].astype(int) - 1
    out = {"active": np.zeros(n, bool)}
    out["active"][idx] = True
    for key, names in (
        ("position", ("x", "y", "z")),
        ("velocity", ("vx", "vy", "vz")),
        ("angular_velocity", ("omegax", "omegay", "omegaz")),
    ):
        a = np.full((n, 3), np.nan)
        a[idx] = np.stack([col[c] for c in names], axis=1)
        out[key] = a
    for key in ("radius", "mass"):
        a = np.full(n, np.nan)
        a[idx] = col[key]
        out[key] = a
    step_line = lines.index("ITEM: TIMESTEP")
    out["step"] = int(lines[step_line + 1])
    return out


def read_discharge(path: Path, scene: Scene) -> dict:
    """fix print record -> times after release (s), mass fraction above the outlet, atom count."""
    rows = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts or line.startswith("#") or not re.match(r"^-?\d", parts[0]):
            continue
        rows.append([float(x) for x in parts[:3]])
    rows = np.array(rows, float).reshape(-1, 3)
    total = float(scene.particles.mass().sum())
    times = (rows[:, 0] - scene.settle_steps) * scene.dt
    keep = times > 0
    return {
        "time_s": times[keep].tolist(),
        "fraction_in_funnel": (rows[keep, 1] / total).tolist(),
        "atoms": rows[keep, 2].astype(int).tolist(),
    }


def discharge_time(times, fractions) -> float | None:
    """First time the fraction above the outlet is <= 1 % (linear interpolation), as jaxdem's."""
    for k, f in enumerate(fractions):
        if f <= DISCHARGED_FRACTION:
            if k == 0:
                return float(times[0])
            t0, t1, f0 = times[k - 1], times[k], fractions[k - 1]
            return float(t0 + (t1 - t0) * (f0 - DISCHARGED_FRACTION) / (f0 - f))
    return None


def loop_times(log_text: str) -> list[float]:
    return [float(m) for m in re.findall(r"Loop time of ([0-9.eE+-]+)", log_text)]


def thermo_cpu(log_text: str, scene: Scene) -> dict:
    """LIGGGHTS' CPU clock through the run after release, from its thermo rows (``step atoms ke cpu``,
    every ``record_every`` steps): ``time_s`` after release and the cumulative ``wall_clock_s`` of
    the whole run (the settling run's loop time added), the form of jaxdem's ``record``."""
    runs = re.split(r"^\s*Step\s+Atoms\s+KinEng\s+CPU\s*$", log_text, flags=re.M)
    settle = loop_times(log_text)[:1]
    if len(runs) < 3 or not settle:
        return {"time_s": [], "wall_clock_s": [], "settle_wall_time_s": None}
    rows = re.findall(r"^\s*(\d+)\s+\d+\s+\S+\s+([0-9.eE+-]+)\s*$", runs[2].split("Loop time")[0], flags=re.M)
    steps = np.array([int(a) for a, _ in rows], float)
    cpu = np.array([float(b) for _, b in rows], float)
    keep = steps > scene.settle_steps
    return {
        "time_s": ((steps[keep] - scene.settle_steps) * scene.dt).tolist(),
        "wall_clock_s": (settle[0] + cpu[keep]).tolist(),
        "settle_wall_time_s": settle[0],
    }


PHASES = ("settle", "discharge", "heap")


def phase_times(record: dict, boundary_s: float, total_s: float) -> dict | None:
    """Wall time of each phase of one run: ``settle`` (plug closed), ``discharge`` (release to
    ``boundary_s``) and ``heap`` (the rest, to ``total_s``, the run's wall time), from the cumulative
    ``wall_clock_s`` at each recorded ``time_s`` (linear interpolation at the boundary).
    None where the record has no clock (a run from before session 25)."""
    t = np.asarray(record.get("time_s") or [], float)
    w = np.asarray([np.nan if x is None else x for x in record.get("wall_clock_s") or []], float)
    settle = record.get("settle_wall_time_s")
    if settle is None or t.size == 0 or w.size != t.size or not np.all(np.isfinite(w)):
        return None
    at = float(np.interp(boundary_s, np.concatenate([[0.0], t]), np.concatenate([[settle], w])))
    return {"settle": float(settle), "discharge": at - float(settle), "heap": float(total_s) - at}


def compile_phase_times(record: dict, boundary_s: float, total_s: float | None) -> dict | None:
    """jaxdem's tracing and compiling per phase (the part of :func:`phase_times` spent on it), from
    ``compile_clock_s`` / ``settle_compile_s`` of its record; None where they are missing (a run from
    before session 26, or resumed from such a checkpoint)."""
    clock = {
        "time_s": record.get("time_s"),
        "wall_clock_s": record.get("compile_clock_s"),
        "settle_wall_time_s": record.get("settle_compile_s"),
    }
    return None if total_s is None else phase_times(clock, boundary_s, total_s)


def add_phase_times(runs: dict) -> None:
    """Each seed's phase times, in place (``phases``), with one boundary for both codes: the later
    of their two discharge times (the heap phase is then the same span of simulated time in both)."""
    if "liggghts" not in runs or "jaxdem" not in runs:
        return
    for lig, jax_ in zip(runs["liggghts"], runs["jaxdem"], strict=False):
        ends = [r["discharge_time_s"] for r in (lig, jax_) if r.get("discharge_time_s") is not None]
        if not ends:
            continue
        boundary = max(ends)
        lig["phases"] = phase_times(lig.get("cpu_record", {}), boundary, lig["loop_time_s"])
        jax_["phases"] = phase_times(jax_["record"], boundary, jax_["wall_time_s"])
        jax_["compile_phases"] = compile_phase_times(jax_["record"], boundary, jax_.get("compile_time_s"))
        for r in (lig, jax_):
            r["phase_boundary_s"] = boundary


def format_phases(runs: dict) -> str | None:
    """Mean wall time per phase over the seeds, both codes and their ratio (LIGGGHTS / jaxdem)."""
    if "liggghts" not in runs or "jaxdem" not in runs:
        return None
    pairs = [(a["phases"], b["phases"]) for a, b in zip(runs["liggghts"], runs["jaxdem"], strict=False)]
    pairs = [(a, b) for a, b in pairs if a and b]
    if not pairs:
        return None
    bound = np.mean([r["phase_boundary_s"] for r in runs["jaxdem"] if r.get("phase_boundary_s") is not None])
    lines = [f"wall time per phase (mean over {len(pairs)} seed(s); discharge: release to {bound:.3g} s)"]
    compiles = [r.get("compile_phases") for r in runs["jaxdem"]]
    compiles = [c for c in compiles if c] if all(compiles) else []
    head = f"  {'phase':10s} {'LIGGGHTS [s]':>13s} {'jaxdem [s]':>11s} {'ratio':>7s}"
    lines.append(head + (f" {'jaxdem compiling [s]':>21s}" if compiles else ""))
    for phase in PHASES:
        a = float(np.mean([p[0][phase] for p in pairs]))
        b = float(np.mean([p[1][phase] for p in pairs]))
        row = f"  {phase:10s} {a:13.1f} {b:11.1f} {a / b if b > 0 else float('nan'):7.3f}"
        lines.append(row + (f" {np.mean([c[phase] for c in compiles]):21.1f}" if compiles else ""))
    return "\n".join(lines)


def run_liggghts(binary: str, scene: Scene, folder: Path, *, timeout_s: float | None = None) -> dict:
    from jaxdem.funnel.measure import at_rest, heap_metrics

    files = write_liggghts_case(scene, folder)
    cmd = [binary, "-in", files["input"].name, "-log", files["log"].name]
    t0 = time.perf_counter()
    with open(folder / "screen.txt", "w") as screen:
        proc = subprocess.run(cmd, cwd=folder, stdout=screen, stderr=subprocess.STDOUT, timeout=timeout_s)
    wall = time.perf_counter() - t0
    screen_text = (folder / "screen.txt").read_text(errors="replace")
    if proc.returncode != 0 or not files["dump"].exists():
        tail = "\n".join(screen_text.splitlines()[-25:])
        raise RuntimeError(f"LIGGGHTS failed (exit {proc.returncode}) in {folder}:\n{tail}")
    p = scene.particles
    dump = read_dump(files["dump"], p.n)
    a = dump["active"]
    masses = p.mass()
    checks = {
        "max_rel_radius_diff": float(np.nanmax(np.abs(dump["radius"][a] / p.radius[a] - 1.0))),
        "max_rel_mass_diff": float(np.nanmax(np.abs(dump["mass"][a] / masses[a] - 1.0))),
        "final_step": dump["step"],
        "expected_final_step": scene.settle_steps + scene.main_steps,
    }
    metrics = heap_metrics(dump["position"], p.radius, masses, a, scene.geometry)
    rest, ke_ratio = at_rest(
        np.nan_to_num(dump["velocity"]),
        np.nan_to_num(dump["angular_velocity"]),
        masses,
        p.radius,
        a,
        scene.config.rest_threshold,
    )
    record = read_discharge(files["discharge"], scene)
    log_text = files["log"].read_text(errors="replace") if files["log"].exists() else screen_text
    warnings = sorted(set(re.findall(r"^WARNING: .*$", screen_text, flags=re.M)))
    version = re.search(r"^LIGGGHTS \(Version ([^,)]*)", screen_text, flags=re.M)
    return {
        **_member_numbers(metrics, rest, ke_ratio, p.n, a),
        "discharge_time_s": discharge_time(record["time_s"], record["fraction_in_funnel"]),
        "fraction_left_in_funnel": record["fraction_in_funnel"][-1] if record["fraction_in_funnel"] else None,
        "wall_time_s": wall,
        "loop_time_s": float(sum(loop_times(log_text))),
        "steps": scene.settle_steps + scene.main_steps,
        "checks": checks,
        "warnings": warnings[:20],
        "version": version.group(1) if version else None,
        "record": record,
        "cpu_record": thermo_cpu(log_text, scene),
        "folder": str(folder),
    }


def _member_numbers(metrics, rest, ke_ratio, n, active) -> dict:
    return {
        "heap_height_m": metrics["heap_height_m"],
        "aor_formula_deg": metrics["aor_formula_deg"],
        "aor_image_deg": metrics["aor_image_deg"],
        "aor_image_std_deg": metrics["aor_image_std_deg"],
        "bulk_density_kg_m3": metrics["bulk_density_kg_m3"],
        "n_on_pad": metrics["n_on_pad"],
        "n_lost": int(n - np.count_nonzero(active)),
        "mass_on_pad_kg": metrics["mass_on_pad_kg"],
        "at_rest": bool(rest),
        "kinetic_energy_ratio": float(ke_ratio),
        "profile_r_m": metrics["profile_r_m"],
        "profile_h_m": metrics["profile_h_m"],
    }


# ------------------------------------------------------------ jaxdem side
def run_jaxdem(scene: Scene, folder: Path, *, progress: bool = False) -> dict:
    from jaxdem.funnel.experiment import run_aor

    t0 = time.perf_counter()
    result = run_aor(scene.config, folder, overwrite=True, progress=progress, prepared=scene.prepared)
    wall = time.perf_counter() - t0
    m = result["members"][0]
    keys = (
        "heap_height_m",
        "aor_formula_deg",
        "aor_image_deg",
        "aor_image_std_deg",
        "bulk_density_kg_m3",
        "n_on_pad",
        "n_lost",
        "mass_on_pad_kg",
        "at_rest",
        "kinetic_energy_ratio",
        "profile_r_m",
        "profile_h_m",
        "discharge_time_s",
        "fraction_left_in_funnel",
    )
    return {
        **{k: m[k] for k in keys},
        "wall_time_s": result["wall_time_s"],
        "compile_time_s": result.get("compile_time_s"),
        "wall_time_with_output_s": wall,
        "steps": result["steps"],
        "complete": result["complete"],
        "devices": result.get("devices"),
        "record": result["record"],
        "folder": str(folder),
    }


# -------------------------------------------------------------- reporting
def _stats(values) -> dict:
    v = np.array([np.nan if x is None else float(x) for x in values], float)
    ok = v[np.isfinite(v)]
    return {
        "mean": float(ok.mean()) if ok.size else None,
        "std": float(ok.std(ddof=1)) if ok.size > 1 else (0.0 if ok.size else None),
        "n": int(ok.size),
        "values": [None if not np.isfinite(x) else float(x) for x in v],
    }


def summarize(runs: dict) -> dict:
    summary = {}
    for code, members in runs.items():
        if members:
            summary[code] = {key: _stats([m.get(key) for m in members]) for key, *_ in METRICS}
    if "liggghts" in summary and "jaxdem" in summary:
        lw = summary["liggghts"]["wall_time_s"]["mean"]
        jw = summary["jaxdem"]["wall_time_s"]["mean"]
        summary["wall_time_ratio_liggghts_over_jaxdem"] = lw / jw if lw and jw else None
    return summary


def format_table(summary: dict) -> str:
    codes = [c for c in ("liggghts", "jaxdem") if c in summary]

    def cell(s, factor):
        if s["mean"] is None:
            return "n/a"
        return f"{s['mean'] * factor:.4g} ± {s['std'] * factor:.2g} (n={s['n']})"

    head = ["quantity"] + [f"{c}" for c in codes]
    rows = []
    for key, label, factor, unit in METRICS:
        rows.append([f"{label}" + (f" [{unit}]" if unit else "")] + [cell(summary[c][key], factor) for c in codes])
    if "wall_time_ratio_liggghts_over_jaxdem" in summary and summary["wall_time_ratio_liggghts_over_jaxdem"]:
        rows.append(
            ["wall-time ratio LIGGGHTS / jaxdem", f"{summary['wall_time_ratio_liggghts_over_jaxdem']:.3g}"]
            + [""] * (len(codes) - 1)
        )
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    return repr(x)


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_json_default))
    tmp.replace(path)


# ------------------------------------------------------------------- main
def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, default=3, help="number of fill seeds (0, 1, ...), default 3")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument(
        "--particles",
        type=int,
        default=None,
        help="particle count (default: the paper's count for the material, 1946 for sawdust)",
    )
    ap.add_argument("--duration", type=float, default=6.0, help="simulated time after release, s (default 6)")
    ap.add_argument("--settle", type=float, default=0.3, help="settling time with the plug closed, s (default 0.3)")
    ap.add_argument("--material", default=DEFAULT_MATERIAL)
    ap.add_argument(
        "--restitution",
        type=float,
        default=DEFAULT_RESTITUTION,
        help="particle-particle restitution of the matched scene (LIGGGHTS needs > 0.05; default 0.1)",
    )
    ap.add_argument(
        "--normal",
        choices=("hertz", "jkr"),
        default="hertz",
        help="jaxdem normal law (surface energy is 0 either way; default hertz)",
    )
    ap.add_argument(
        "--rolling-radius",
        choices=("effective", "contact"),
        default="effective",
        help="jaxdem CDT lever arm; 'effective' (R*) is what LIGGGHTS cdt uses (default)",
    )
    ap.add_argument(
        "--rolling-variant",
        choices=("jaxdem", "liggghts"),
        default="liggghts",
        help="jaxdem's constant torque: LIGGGHTS' cdt (plain -mu_r F R* w/|w|, normal component removed; "
        "default) or jaxdem's own (static hold near rest, resists twisting)",
    )
    ap.add_argument(
        "--friction-rule",
        choices=("elastic_load", "liggghts"),
        default="liggghts",
        help="jaxdem's Coulomb limit: LIGGGHTS' mu_s x |total normal force| on the spring alone (default), "
        "or jaxdem's own mu_s x elastic Hertz load on spring + damping",
    )
    ap.add_argument(
        "--mesh-capacity",
        type=int,
        default=MESH_CAPACITY,
        help=f"jaxdem funnel-mesh contact slots per particle (default {MESH_CAPACITY})",
    )
    ap.add_argument(
        "--jaxdem-funnel",
        choices=("mesh", "analytic"),
        default="mesh",
        help="jaxdem's funnel: the same STL mesh as LIGGGHTS (default) or the exact cone (3x faster)",
    )
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="jaxdem precision")
    ap.add_argument("--out", type=Path, default=Path("runs/liggghts_crosscheck"))
    ap.add_argument("--jaxdem-only", action="store_true", help="run only jaxdem (no LIGGGHTS needed)")
    ap.add_argument("--liggghts-only", action="store_true", help="run only LIGGGHTS")
    ap.add_argument(
        "--write-only",
        action="store_true",
        help="write the LIGGGHTS cases (STL, data, input) and exit without running anything",
    )
    ap.add_argument("--liggghts-timeout", type=float, default=None, help="seconds per LIGGGHTS run")
    ap.add_argument("--progress", action="store_true", help="jaxdem progress bar")
    args = ap.parse_args(argv)
    if args.jaxdem_only and args.liggghts_only:
        ap.error("--jaxdem-only and --liggghts-only exclude each other")
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    binary = None
    if not args.jaxdem_only and not args.write_only:
        binary = find_liggghts()
        if binary is None:
            print(not_found_message())
            return 0
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if binary:
        print(f"LIGGGHTS: {binary} (serial, one process)")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    cache = None
    if not args.write_only and not args.liggghts_only:
        from jaxdem.compile_cache import enable as enable_compilation_cache

        cache = enable_compilation_cache()
        print(
            f"jaxdem's compilation cache: {cache} (as `jaxdem aor` keeps it; JAXDEM_COMPILATION_CACHE=off compiles "
            "every program in every run)"
            if cache
            else "jaxdem's compilation cache: off (every program is compiled in every run)"
        )
    report = {
        "settings": settings,
        "compilation_cache": None if cache is None else str(cache),
        "liggghts_binary": binary,
        "seeds": seeds,
        "runs": {},
        "scenes": [],
        "complete": False,
    }
    runs = {"liggghts": [], "jaxdem": []}
    if args.jaxdem_only:
        del runs["liggghts"]
    if args.liggghts_only:
        del runs["jaxdem"]
    report["runs"] = runs
    json_path = out / "crosscheck.json"
    for seed in seeds:
        scene = build_scene(
            seed,
            material=args.material,
            n_particles=args.particles,
            duration_s=args.duration,
            settle_s=args.settle,
            restitution=args.restitution,
            normal=args.normal,
            rolling_radius=args.rolling_radius,
            rolling_variant=args.rolling_variant,
            friction_rule=args.friction_rule,
            dtype=args.dtype,
            mesh_capacity=args.mesh_capacity,
            jaxdem_funnel=args.jaxdem_funnel,
        )
        report["scenes"].append(
            {
                "seed": seed,
                "dt_s": scene.dt,
                "settle_steps": scene.settle_steps,
                "main_steps": scene.main_steps,
                "values": scene.values,
                "particles": scene.particles.describe(),
                "fill": scene.prepared.fill_info[0],
                "law": dataclasses.asdict(scene.prepared.sim.model.law),
                "warnings": scene.prepared.warnings,
            }
        )
        if args.write_only:
            files = write_liggghts_case(scene, out / "liggghts" / f"seed{seed}")
            print(f"seed {seed}: wrote {files['input']} ({scene.particles.n} particles, dt {scene.dt:.4g} s)")
            continue
        if "liggghts" in runs:
            print(
                f"seed {seed}: LIGGGHTS ({scene.particles.n} particles, {scene.settle_steps + scene.main_steps} "
                f"steps of {scene.dt:.4g} s) ...",
                flush=True,
            )
            r = run_liggghts(binary, scene, out / "liggghts" / f"seed{seed}", timeout_s=args.liggghts_timeout)
            runs["liggghts"].append({"seed": seed, **r})
            print(
                f"  LIGGGHTS: AoR formula {r['aor_formula_deg']:.2f} deg, image {r['aor_image_deg']:.2f} deg, "
                f"wall {r['wall_time_s']:.1f} s",
                flush=True,
            )
        if "jaxdem" in runs:
            print(f"seed {seed}: jaxdem ...", flush=True)
            r = run_jaxdem(scene, out / "jaxdem" / f"seed{seed}", progress=args.progress)
            runs["jaxdem"].append({"seed": seed, **r})
            print(
                f"  jaxdem:   AoR formula {r['aor_formula_deg']:.2f} deg, image {r['aor_image_deg']:.2f} deg, "
                f"wall {r['wall_time_s']:.1f} s",
                flush=True,
            )
        report["summary"] = summarize(runs)
        write_json(json_path, report)
    if args.write_only:
        write_json(json_path, report)
        return 0
    add_phase_times(runs)
    report["summary"] = summarize(runs)
    report["complete"] = True
    write_json(json_path, report)
    print()
    print(
        f"fixed-funnel AoR, {args.material}, {report['scenes'][0]['particles']['n_particles']} particles, "
        f"{args.duration:g} s after release, dt {report['scenes'][0]['dt_s']:.4g} s, seeds {seeds} "
        f"(mean ± std over seeds)"
    )
    print(format_table(report["summary"]))
    phases = format_phases(runs)
    if phases:
        print("\n" + phases)
    print(f"\nwrote {json_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
