"""Calibration job configuration: a TOML file (or defaults for a preset), validated before anything runs.

Contract: :func:`load_config` reads a TOML file, :func:`default_config` builds
the default job of a material preset; both return a :class:`CalibrationConfig`
whose every field is checked (unknown keys, missing std, bounds outside the
physical range or inverted, a budget that cannot confirm anything), raising
:class:`ConfigError` naming the file and key. The format::

    material = "sawdust"                 # a preset: sawdust, tree_leaves, mixture

    [targets]                            # measured observables, each with its std
    aor_image_deg   = { value = 39.28, std = 0.88 }
    aor_formula_deg = { value = 37.85, std = 0.865 }

    [parameters]                         # calibrated: [lower, upper] in the key's unit
    static_friction = [0.01, 0.8]
    rolling_friction = [0.01, 0.8]
    jkr_surface_energy_J_m2 = [0.05, 0.5] # default job: [0, 0.05], see DEFAULT_MAX_SURFACE_ENERGY
    restitution = [0.1, 0.8]

    [fixed]                              # other values (default: the preset's best fit)
    shear_modulus_MPa = 6.0

    [scene]                              # the scene simulated while optimising (a proxy)
    particles = 600                      # count; particle size stays the paper's
    outlet_diameter_mm = 45.0
    outlet_height_mm = 60.0
    pad_diameter_mm = 100.0
    duration_s = 1.5                     # after release (0.8 until session 34: slow discharges did not finish)
    settle_s = 0.05
    dtype = "float64"

    [optimizer]
    starts = 2                           # multi-start batch, one run
    seeds = 2                            # fills per start (common to all starts)
    iterations = 6
    learning_rate = 0.35                 # Adam, in the unconstrained (logit) space
    windows = 2                          # differentiated windows per rollout
    window_steps = 300
    seed = 0                             # starting points (Latin hypercube)
    start = "best-fit"                   # start 0 at the paper's set (outside bounds: midpoint); "latin-hypercube"

    [confirm]
    top = 2                              # best candidates confirmed (one per start; default min(2, starts))
    seeds = 3                            # fresh fills per candidate (seeds 1000, 1001, ...)
    full = false                         # true: confirm on the paper's scene (N, geometry, 6 s);
                                         # then top defaults to 1 and seeds to 9 (FULL_CONFIRM_*)
    refine = 0                           # rounds that shift the proxy's targets by the offset the last
                                         # confirmation measured, optimise again and confirm on fresh
                                         # fills (calibrate.refine); they stop once within every std

Observables: ``aor_formula_deg, aor_image_deg, heap_height_mm,
bulk_density_kg_m3, discharge_time_s, mass_on_pad_g``. Defaults are the
documented smaller job that finishes within about 30 minutes on a 2-core
machine; ``--full`` (or ``[confirm] full = true``) is the full job, whose
confirmation runs on the paper's scene and, unless the file names ``top`` or
``seeds``, confirms the best candidate over nine fills.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from jaxdem.errors import ParameterError
from jaxdem.materials import MATERIALS, preset

from .space import DEFAULT_CALIBRATED, SI_TO_USER, USER_KEYS, ParameterSpace

OBSERVABLES = {  # name -> (unit, what it is)
    "aor_formula_deg": ("deg", "atan(H / (d/2)) of the heap"),
    "aor_image_deg": ("deg", "mean slope of lines fitted to the side-silhouette flanks"),
    "heap_height_mm": ("mm", "heap height on the pad"),
    "bulk_density_kg_m3": ("kg/m3", "mass on the pad over the heap volume"),
    "discharge_time_s": ("s", "time until 99 % of the sample has left the funnel"),
    "mass_on_pad_g": ("g", "mass resting on the pad"),
}
SECTIONS = {"material", "targets", "parameters", "fixed", "scene", "optimizer", "confirm"}
SCENE_KEYS = {
    "particles": int,
    "outlet_diameter_mm": float,
    "outlet_height_mm": float,
    "pad_diameter_mm": float,
    "cone_angle_deg": float,
    "top_diameter_mm": float,
    "duration_s": float,
    "settle_s": float,
    "dtype": str,
}
OPTIMIZER_KEYS = {
    "starts": int,
    "seeds": int,
    "iterations": int,
    "learning_rate": float,
    "windows": int,
    "window_steps": int,
    "seed": int,
    "start": str,
}
STARTS = ("best-fit", "latin-hypercube")
CONFIRM_KEYS = {"top": int, "seeds": int, "full": bool, "refine": int}

# The full job's confirmation defaults: the best candidate only, over nine fresh fills. On the paper's
# scene (1946 particles, 6 s) a candidate's fills scatter by 1.0-1.6 deg from fill to fill (session 35),
# so three fills leave the mean's standard error at 0.6-0.9 deg, as large as the measurement stds
# (0.87-0.88 deg for sawdust), and their verdict is a coin toss; nine leave it near half of it (0.35 and
# 0.53 deg over session 35's nine fills). The proxy's reason for a second candidate (its best start can
# arch the outlet in a fresh fill) did not appear there: both candidates emptied every fill. Nine
# members cost about as much as session 35's 2 x 3 plus half again (session 36: 38 of the job's 46 minutes).
FULL_CONFIRM_TOP = 1
FULL_CONFIRM_SEEDS = 9


# The default job's upper bound on the JKR surface energy (J/m², jaxdem's = EDEM's convention). In
# jaxdem's reconstruction of the paper's scene (its particle count and sample mass, so each sawdust
# particle weighs 0.50 mN) every value of the paper's Table 1 range for sawdust (0.05-0.5) arches the
# 45 mm outlet: measured on the 1946-particle scene, gamma = 0.06 left 77 % of the sample in the funnel
# after 1.5 s, 0.12 (F5) 96.5 %; on the default proxy scene, gamma = 0.03 discharged in 0.5 s while
# 0.02 with rolling friction 0.3 did not empty in 0.8 s (docs/seed_reproduction.md). An arched
# funnel has no heap to compare with the measured one, and the windowed gradient cannot see the
# arching threshold, so the default job searches [0, min(Table 1 upper, 0.05)] (0.05: the paper's
# lower bound for sawdust); a [parameters] entry in a config file restores any range.
DEFAULT_MAX_SURFACE_ENERGY = 0.05


def _default_bounds(mat, name: str) -> tuple:
    lo, hi = mat.ranges[name]
    if name == "surface_energy":
        return (0.0, min(hi, DEFAULT_MAX_SURFACE_ENERGY))
    return (lo, hi)


class ConfigError(ParameterError):
    """A calibration configuration that cannot run; the message names the file and key."""


@dataclasses.dataclass(frozen=True)
class Target:
    name: str
    value: float
    std: float


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    particles: int = 600
    outlet_diameter_mm: float = 45.0
    outlet_height_mm: float = 60.0
    pad_diameter_mm: float = 100.0
    cone_angle_deg: float = 60.0
    top_diameter_mm: float = 150.0
    # 1.5 s after release: near the measured angles the proxy discharges in 0.7-1.35 s (session 31), so a 0.8 s
    # run (the default until session 34) ended many fills with part of the sample still in the funnel, and the
    # loss and the confirmation read a slow discharge as an arch (README: Calibration, session 34)
    duration_s: float = 1.5
    settle_s: float = 0.05
    dtype: str = "float64"


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    starts: int = 2
    seeds: int = 2
    iterations: int = 6
    learning_rate: float = 0.35
    windows: int = 2
    window_steps: int = 300
    seed: int = 0
    # "latin-hypercube": every start sampled in the bounds (seeded); "best-fit": start 0 at the base
    # parameters (a material job: the paper's best fit; a value outside its bounds -> the bounds' midpoint),
    # the others sampled. A material job defaults to "best-fit", a study calibration to "latin-hypercube".
    start: str = "latin-hypercube"


@dataclasses.dataclass(frozen=True)
class ConfirmConfig:
    # two by default: on the proxy the best start's candidate can sit at the outlet's arching threshold
    # and half-block in a fresh fill (session 11's default job: 41 % left in the funnel), and the
    # other start's candidate is then the better calibration; a third start's adds little
    top: int = 2
    seeds: int = 3
    full: bool = False
    # refinement rounds after the first confirmation (calibrate.refine): 0 keeps the job as it was; each
    # round costs an optimisation on the proxy and a confirmation as large as the first
    refine: int = 0


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    material: str
    targets: tuple  # of Target
    space: ParameterSpace
    fixed: dict  # SI key -> value (on top of the preset's best fit)
    scene: SceneConfig
    optimizer: OptimizerConfig
    confirm: ConfirmConfig
    source: str = "<defaults>"

    def to_dict(self) -> dict:
        return {
            "material": self.material,
            "targets": {t.name: {"value": t.value, "std": t.std} for t in self.targets},
            "parameters": {
                n: [lo, hi] for n, lo, hi in zip(self.space.names, self.space.lower, self.space.upper, strict=True)
            },
            "fixed": dict(self.fixed),
            "scene": dataclasses.asdict(self.scene),
            "optimizer": dataclasses.asdict(self.optimizer),
            "confirm": dataclasses.asdict(self.confirm),
            "source": self.source,
        }

    def job_description(self) -> dict:
        """:meth:`to_dict` without ``confirm.refine``: the identity of the job's first round (its folder
        key and its optimiser's checkpoint). Why: refinement rounds only add to a job, so asking for one
        more round on a finished job reuses its optimisation and confirmation instead of refusing the
        folder or starting again (and a job written before ``refine`` existed keeps its key)."""
        d = self.to_dict()
        d["confirm"] = {k: v for k, v in d["confirm"].items() if k != "refine"}
        return d


def _typed(section: dict, keys: dict, where: str, cls):
    values = {}
    for key, value in section.items():
        if key not in keys:
            raise ConfigError(f"{where}: unknown key '{key}'; known: {', '.join(keys)}")
        kind = keys[key]
        ok = isinstance(value, kind) or (kind is float and isinstance(value, int) and not isinstance(value, bool))
        if kind is int and isinstance(value, bool):
            ok = False
        if not ok:
            raise ConfigError(f"{where}.{key}: expected {kind.__name__}, got {value!r}")
        values[key] = kind(value)
    return cls(**values)


def _check_numbers(cfg: CalibrationConfig, where: str) -> None:
    s, o, c = cfg.scene, cfg.optimizer, cfg.confirm
    positive = {
        "scene.particles": s.particles,
        "scene.outlet_diameter_mm": s.outlet_diameter_mm,
        "scene.outlet_height_mm": s.outlet_height_mm,
        "scene.pad_diameter_mm": s.pad_diameter_mm,
        "scene.duration_s": s.duration_s,
        "optimizer.starts": o.starts,
        "optimizer.seeds": o.seeds,
        "optimizer.learning_rate": o.learning_rate,
        "optimizer.windows": o.windows,
        "optimizer.window_steps": o.window_steps,
        "confirm.seeds": c.seeds,
        "confirm.top": c.top,
    }
    for key, value in positive.items():
        if not value > 0:
            raise ConfigError(f"{where}: {key} must be positive, got {value}")
    if o.iterations < 1:
        raise ConfigError(f"{where}: optimizer.iterations must be at least 1, got {o.iterations}")
    if c.top > o.starts:
        raise ConfigError(f"{where}: confirm.top = {c.top} exceeds optimizer.starts = {o.starts}")
    if o.start not in STARTS:
        raise ConfigError(f"{where}: optimizer.start must be one of {', '.join(STARTS)}, got '{o.start}'")
    if s.dtype not in ("float32", "float64"):
        raise ConfigError(f"{where}: scene.dtype must be 'float32' or 'float64', got '{s.dtype}'")
    if s.settle_s < 0:
        raise ConfigError(f"{where}: scene.settle_s must be >= 0, got {s.settle_s}")
    if c.seeds < 2:
        raise ConfigError(f"{where}: confirm.seeds = {c.seeds} gives no std over seeds; use at least 2 (3 advised)")
    if c.refine < 0:
        raise ConfigError(f"{where}: confirm.refine must be >= 0 (refinement rounds), got {c.refine}")


def _parse(data: dict, where: str, full: bool = False) -> CalibrationConfig:
    unknown = set(data) - SECTIONS
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; sections are {', '.join(sorted(SECTIONS))}")
    material = data.get("material")
    if material not in MATERIALS:
        raise ConfigError(f"{where}: material = {material!r} is not a preset; use one of {', '.join(MATERIALS)}")
    mat = preset(material)

    targets_in = data.get("targets")
    if targets_in is None:
        targets_in = {
            "aor_image_deg": {"value": mat.measured["aor_image_mean_deg"], "std": mat.measured["aor_image_std_deg"]},
            "aor_formula_deg": {
                "value": mat.measured["aor_formula_mean_deg"],
                "std": mat.measured["aor_formula_std_deg"],
            },
        }
    if not targets_in:
        raise ConfigError(f"{where}: [targets] is empty; give at least one measured observable")
    targets = []
    for name, t in targets_in.items():
        if name not in OBSERVABLES:
            raise ConfigError(f"{where}: targets.{name}: unknown observable; known: {', '.join(OBSERVABLES)}")
        if not isinstance(t, dict) or set(t) - {"value", "std"}:
            raise ConfigError(f"{where}: targets.{name} must be a table {{ value = ..., std = ... }}")
        if "std" not in t:
            raise ConfigError(
                f"{where}: targets.{name} has no std: every target needs its measurement standard deviation"
            )
        if "value" not in t:
            raise ConfigError(f"{where}: targets.{name} has no value")
        try:
            value, std = float(t["value"]), float(t["std"])
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: targets.{name}: value and std must be numbers") from None
        if not std > 0:
            raise ConfigError(f"{where}: targets.{name}.std must be positive, got {std}")
        targets.append(Target(name, value, std))

    params_in = data.get("parameters")
    if params_in is None:  # the default job: Table 1, the surface energy capped (DEFAULT_MAX_SURFACE_ENERGY)
        params_in = {
            SI_TO_USER[n][0]: [x / SI_TO_USER[n][1] for x in _default_bounds(mat, n)] for n in DEFAULT_CALIBRATED
        }
    names, lows, highs = [], [], []
    for key, bounds in params_in.items():
        if key not in USER_KEYS:
            raise ConfigError(f"{where}: parameters.{key}: unknown parameter; known: {', '.join(USER_KEYS)}")
        if not (isinstance(bounds, list) and len(bounds) == 2 and all(isinstance(b, (int, float)) for b in bounds)):
            raise ConfigError(f"{where}: parameters.{key} must be [lower, upper], got {bounds!r}")
        si, factor = USER_KEYS[key]
        names.append(si)
        lows.append(float(bounds[0]) * factor)
        highs.append(float(bounds[1]) * factor)
    try:
        space = ParameterSpace(tuple(names), tuple(lows), tuple(highs))
    except ParameterError as e:
        raise ConfigError(f"{where}: [parameters]: {e}") from None

    fixed = {}
    for key, value in (data.get("fixed") or {}).items():
        if key not in USER_KEYS:
            raise ConfigError(f"{where}: fixed.{key}: unknown parameter; known: {', '.join(USER_KEYS)}")
        si, factor = USER_KEYS[key]
        if si in space.names:
            raise ConfigError(f"{where}: fixed.{key} is also calibrated in [parameters]")
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ConfigError(f"{where}: fixed.{key} must be a number, got {value!r}")
        fixed[si] = float(value) * factor

    cfg = CalibrationConfig(
        material=material,
        targets=tuple(targets),
        space=space,
        fixed=fixed,
        scene=_typed(data.get("scene") or {}, SCENE_KEYS, f"{where} [scene]", SceneConfig),
        optimizer=_typed(
            {"start": "best-fit", **(data.get("optimizer") or {})},
            OPTIMIZER_KEYS,
            f"{where} [optimizer]",
            OptimizerConfig,
        ),
        confirm=_typed(_confirm_section(data, full), CONFIRM_KEYS, f"{where} [confirm]", ConfirmConfig),
        source=where,
    )
    _check_numbers(cfg, where)
    return cfg


def _confirm_section(data: dict, full: bool = False) -> dict:
    """The [confirm] table, ``top`` defaulting to the default top or the number of starts if fewer (a
    ``top`` the file names is checked against the starts as it stands). ``full`` (``--full``) sets
    ``full = true``; a confirmation on the paper's scene defaults to FULL_CONFIRM_TOP and _SEEDS."""
    section = dict(data.get("confirm") or {})
    if full:
        section["full"] = True
    if section.get("full") is True:
        section.setdefault("top", FULL_CONFIRM_TOP)
        section.setdefault("seeds", FULL_CONFIRM_SEEDS)
    if "top" not in section:
        starts = (data.get("optimizer") or {}).get("starts", OptimizerConfig.starts)
        if isinstance(starts, int) and not isinstance(starts, bool) and starts > 0:
            section["top"] = min(ConfirmConfig.top, starts)
    return section


def load_config(path, *, full: bool = False) -> CalibrationConfig:
    """The job a TOML file describes; ``full`` as ``--full``: ``[confirm] full = true``."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"configuration file '{path}' does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return _parse(data, str(path), full)


def default_config(material: str, *, full: bool = False, **overrides) -> CalibrationConfig:
    """The default job for a preset (the paper's measured AoR, Table 1 bounds but the surface energy's);
    ``full``: the full job (confirmation on the paper's scene, FULL_CONFIRM_TOP x FULL_CONFIRM_SEEDS)."""
    data = {"material": material}
    data.update(overrides)
    return _parse(data, f"<default config for {material}>", full)
