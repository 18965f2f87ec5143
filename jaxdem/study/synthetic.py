"""Synthetic studies with a hidden effect: a design + a ground-truth model -> a study folder to diagnose.

Contract: :func:`load_design` reads a *design* TOML file into a :class:`Design`,
or raises :class:`~jaxdem.study.source.StudyError` naming file, line and field
(unknown keys, an empty design, a bad noise std, a bad truth model, an
experiment that ``load_study`` would refuse) before anything is simulated.
:func:`synthesize` simulates every experiment of the design with the truth
model (one batch over the truth seeds per experiment), averages each
observable over the seeds (the *noiseless* value), adds Gaussian measurement
noise ``N(0, std²)`` drawn with ``numpy.random.default_rng(noise_seed)``, and
writes a study folder that :func:`~jaxdem.study.format.load_study` reads:

* ``DIR/study.toml`` -- the design's experiments (``[defaults]`` +
  ``[[experiment]]``; a factorial design written out, one experiment per
  combination);
* ``DIR/measurements.csv`` -- one row per experiment and measured observable,
  with ``std = sqrt(noise std² + s² / n)`` (s: spread of the n truth fills; :func:`reported_std`);
* ``DIR/truth.json`` -- the answer key: the truth model (as written and in SI),
  its effect strengths, per experiment and observable the noiseless mean, the
  simulation std over the seeds, the per-seed values, the noise drawn, the seeds,
  the noise seed and the versions;
* ``DIR/truth_runs/<id>/`` -- the truth's simulations (reused when the same
  configuration is asked for again, e.g. with another noise seed).

**A diagnosis must never read** ``truth.json`` or ``truth_runs/`` (the runs
hold the truth's parameters too); ``study.toml`` names neither the design file
nor the truth, but the design's ``title``, ``description`` and the experiments'
``description`` are copied into it, so a design must not give the answer there.

Noise draws: one standard normal ``z`` per (experiment, observable), in the
order of the experiments and of the ``[noise]`` table, also for a value the
simulation could not give (skipped, with a warning) so that the other draws do
not move. The measured value is ``noiseless + std * z``. The truth seeds
default to ``1000, 1001, ...``: disjoint from the seeds ``0 ... N-1`` a study's
own simulations use, so a model simulated for the study never reuses the fills
that made the measurements. The format is documented in ``docs/synthetic.md``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
from pathlib import Path

import numpy as np

from . import format as study_format
from . import modelspec
from .format import load_study
from .modelspec import ModelSpec, load_model
from .observables import OBSERVABLES
from .source import StudyError, TomlLines, read_toml

SHIPPED = Path(__file__).resolve().parent.parent / "data" / "designs"
TRUTH_FILE = "truth.json"
RUNS_FOLDER = "truth_runs"
TRUTH_SEED_START = 1000  # a seed count N gives truth seeds 1000 ... 1000 + N - 1
DEFAULT_SEEDS = 3

# Measurement std of each observable (its unit) used where the design writes "default", and the
# default set of measured observables (the seed paper's two angles) when there is no [noise] table.
# Angles: the seed paper's Table 2 (std over 12-18 tests: image 0.88-1.70°, formula 0.59-1.26°);
# the others are not in the paper and are typical lab precisions (assumed): a ruler on the heap
# apex (1 mm), bulk density from mass and profile (5 kg/m³, a few %), a stopwatch or video on the
# discharge (0.05 s), a balance plus the spill's variation (0.2 g).
DEFAULT_NOISE = {
    "aor_formula_deg": 0.9,
    "aor_image_deg": 1.2,
    "heap_height_mm": 1.0,
    "bulk_density_kg_m3": 5.0,
    "discharge_time_s": 0.05,
    "mass_on_pad_g": 0.2,
}
PAPER_OBSERVABLES = ("aor_image_deg", "aor_formula_deg")

TOP_KEYS = ("title", "description", "seeds", "noise_seed", "truth", "noise", "defaults", "experiment", "design")
# short factor names -> the experiment key (both spellings are accepted in [design])
FACTOR_ALIASES = {
    "outlet_diameter_mm": "funnel_outlet_diameter_mm",
    "outlet_height_mm": "funnel_outlet_height_mm",
    "cone_angle_deg": "funnel_cone_angle_deg",
    "top_diameter_mm": "funnel_top_diameter_mm",
}
NOT_FACTORS = ("id", "seeds", "description")
# how a factor appears in a generated experiment id ("d30-h80-r2.5")
ID_ABBREVIATIONS = {
    "funnel_outlet_diameter_mm": "d",
    "funnel_outlet_height_mm": "h",
    "particle_radius_mm": "r",
    "pad_diameter_mm": "pad",
    "sample_mass_g": "m",
    "particle_radius_spread": "s",
    "funnel_cone_angle_deg": "cone",
    "funnel_top_diameter_mm": "top",
    "particle_density_kg_m3": "rho",
    "particle_count": "n",
    "duration_s": "t",
    "settle_s": "settle",
}


@dataclasses.dataclass(frozen=True)
class Design:
    path: Path
    title: str
    description: str
    defaults: dict  # the study's [defaults] (user units, as written)
    entries: tuple  # the study's [[experiment]] tables (user units, as written)
    experiments: tuple  # validated Experiment objects (file/line: the design's)
    factors: dict  # factorial design: experiment key -> values ({} for a list of experiments)
    truth: ModelSpec
    truth_source: str  # "inline" or the model file's path
    truth_table: dict  # the [truth] table or the model file's content (model.toml syntax, as parsed)
    noise: dict  # observable -> measurement std (the observable's unit), in draw order
    seeds: tuple  # truth seeds (averaged to the noiseless value)
    noise_seed: int
    sha256: str


# ------------------------------------------------------------------ reading a design
class _Mapped:
    """The line lookup of ``format``/``modelspec`` helpers, on a table of the design file.

    ``remap(path) -> path`` turns the path the helper asks for (``("defaults", key)``,
    ``("parameters", key)``) into its place in the design; ``prefix`` is put in front of
    the field names of errors raised through :meth:`error` (``truth.parameters.x``).
    """

    def __init__(self, lines: TomlLines, remap, prefix: str = ""):
        self.path, self._lines, self._remap, self._prefix = lines.path, lines, remap, prefix

    def line(self, *path) -> int:
        return self._lines.line(*self._remap(tuple(path)))

    def error(self, path: tuple, field: str, message: str) -> StudyError:
        return StudyError(self.path, self.line(*path), f"{self._prefix}{field}", message)


def resolve_design_path(path) -> Path:
    """A design file, or the name of a shipped one (``hidden_air_drag``, ``hidden_wall_friction``, ``control``)."""
    p = Path(path)
    if not p.exists() and (SHIPPED / f"{path}.toml").is_file():
        return SHIPPED / f"{path}.toml"
    return p


def shipped_designs() -> list:
    return sorted(f.stem for f in SHIPPED.glob("*.toml"))


def load_design(path) -> Design:
    """Read and validate a design file or a shipped design by name (module docstring; ``docs/synthetic.md``)."""
    path = resolve_design_path(path)
    if not path.is_file():
        raise StudyError(path, 0, "", f"no such design file (shipped designs: {', '.join(shipped_designs())})")
    data, lines = read_toml(path)
    for key in data:
        if key not in TOP_KEYS:
            raise lines.error((key,), key, f"unknown top-level key; allowed: {', '.join(TOP_KEYS)}")
    for key in ("title", "description"):
        if key in data and not isinstance(data[key], str):
            raise lines.error((key,), key, f"must be a string, got {data[key]!r}")
    defaults, entries, experiments, factors = _experiments(data, lines)
    truth, source, table = _truth(data, lines, path)
    noise = _noise(data.get("noise"), lines)
    seeds = _truth_seeds(data.get("seeds", DEFAULT_SEEDS), lines)
    noise_seed = data.get("noise_seed", 0)
    if isinstance(noise_seed, bool) or not isinstance(noise_seed, int) or noise_seed < 0:
        raise lines.error(("noise_seed",), "noise_seed", f"must be an integer >= 0, got {noise_seed!r}")
    return Design(
        path=path,
        title=str(data.get("title", "synthetic study")),  # not the file's name: it may name the answer
        description=str(data.get("description", "")),
        defaults=defaults,
        entries=tuple(entries),
        experiments=tuple(experiments),
        factors=factors,
        truth=truth,
        truth_source=source,
        truth_table=table,
        noise=noise,
        seeds=seeds,
        noise_seed=int(noise_seed),
        sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
    )


def _experiments(data: dict, lines: TomlLines):
    has_list, has_design = "experiment" in data, "design" in data
    if has_list and has_design:
        raise lines.error(("design",), "design", "give [[experiment]] tables or a factorial [design], not both")
    if not has_list and not has_design:
        raise lines.error(
            (),
            "experiment",
            "the design has no experiments: add [[experiment]] tables (with [defaults]) or a factorial "
            "[design] (factor = [values], common keys in [design.base])",
        )
    if has_list:
        # same tables at the same paths as in a study.toml: the study's own checks, the design's lines
        sub = {k: data[k] for k in ("defaults", "experiment") if k in data}
        experiments, _ = study_format._experiments(sub, lines)
        return dict(data.get("defaults", {})), [dict(e) for e in data["experiment"]], experiments, {}
    if "defaults" in data:
        raise lines.error(("defaults",), "defaults", "a factorial [design] takes its common keys in [design.base]")
    return _factorial(data["design"], lines)


def _factorial(design, lines: TomlLines):
    if not isinstance(design, dict):
        raise lines.error(("design",), "design", "must be a table: [design] with factor = [values]")
    base = design.get("base", {})
    if not isinstance(base, dict):
        raise lines.error(("design", "base"), "design.base", "must be a table: [design.base]")
    known = set(study_format.REQUIRED) | set(study_format.OPTIONAL)
    for key in base:
        if key == "id" or key not in known:
            raise lines.error(
                ("design", "base", key),
                f"design.base.{key}",
                "not an experiment key (ids are made from the factors)" if key == "id" else _unknown_key(),
            )
    factors, written = {}, {}  # experiment key -> values; experiment key -> name in the file
    for name, values in design.items():
        if name == "base":
            continue
        key = FACTOR_ALIASES.get(name, name)
        where, field = ("design", name), f"design.{name}"
        if key in NOT_FACTORS or key not in known:
            message = f"'{key}' cannot be a factor" if key in NOT_FACTORS else _unknown_key(factor=True)
            raise lines.error(where, field, message)
        if key in factors:
            raise lines.error(where, field, f"the factor '{key}' is given twice (as '{written[key]}' and '{name}')")
        if key in base:
            raise lines.error(where, field, f"'{key}' is both a factor and a [design.base] key")
        if not isinstance(values, list) or not values:
            raise lines.error(where, field, f"a factor takes a non-empty list of values, got {values!r}")
        if len({repr(v) for v in values}) != len(values):
            raise lines.error(where, field, f"repeats a value: {values!r}")
        factors[key], written[key] = values, name
    if not factors:
        raise lines.error(
            ("design",), "design", "empty design: give at least one factor, e.g. outlet_diameter_mm = [24, 30]"
        )

    def remap(path):  # study-format paths -> places in the design
        if path[:1] == ("defaults",):
            return ("design", "base", *path[1:])
        if path[:1] == ("experiment",) and len(path) >= 3 and path[2] in written:
            return ("design", written[path[2]])
        return ("design",)

    mapped = _Mapped(lines, remap)
    varying = [k for k, v in factors.items() if len(v) > 1]
    entries, experiments, seen = [], [], {}
    for k, combination in enumerate(itertools.product(*factors.values())):
        values = dict(zip(factors, combination, strict=True))
        eid = "-".join(_id_part(key, values[key], factors[key].index(values[key])) for key in varying) or "e0"
        if eid in seen:
            raise lines.error(("design",), "design", f"two combinations give the experiment id '{eid}'")
        seen[eid] = k
        entry = {"id": eid, **values}
        try:
            e = study_format._experiment(k, {**base, **entry}, set(entry), mapped)
            study_format._check_experiment(e)
        except StudyError as err:
            raise StudyError(err.file, err.line, err.field, f"{err.reason} (combination '{eid}')") from None
        entries.append(entry)
        experiments.append(e)
    return dict(base), entries, experiments, factors


def _unknown_key(factor: bool = False) -> str:
    keys = [*study_format.REQUIRED, *study_format.OPTIONAL]
    if factor:
        keys = [k for k in keys if k not in NOT_FACTORS] + list(FACTOR_ALIASES)
    return f"unknown {'factor' if factor else 'key'}; known: {', '.join(keys)}"


def _id_part(key: str, value, index: int) -> str:
    """A factor's part of a generated id: a preset's name, ``material<k>`` for a table, else ``d30``."""
    if isinstance(value, str):
        return value
    if isinstance(value, dict):
        return f"material{index}"
    abbreviation = ID_ABBREVIATIONS.get(key, key)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    return f"{abbreviation}{value:g}" if number else f"{abbreviation}{value}"


def _truth(data: dict, lines: TomlLines, design_path: Path):
    """The ground-truth model: an inline [truth] table (model.toml syntax) or a path to a model file."""
    raw = data.get("truth")
    if raw is None:
        raise lines.error(
            (), "truth", 'missing: give the ground-truth model as a [truth] table or truth = "model.toml"'
        )
    if isinstance(raw, str):
        model_path = (design_path.parent / raw).resolve()
        model = load_model(model_path)  # its errors name the model file
        table, _ = read_toml(model_path)
        source = str(model_path)
    elif isinstance(raw, dict):
        model = _inline_model(raw, lines, design_path)
        table, source = raw, "inline"
    else:
        raise lines.error(("truth",), "truth", f"must be a [truth] table or a model file path, got {raw!r}")
    bounded = [n for n, e in model.effects.items() if e.bounds is not None]
    if model.calibrate or bounded:
        inline = isinstance(raw, dict)
        where, field = ("truth", "calibrate"), "truth.calibrate"
        if not model.calibrate:
            where, field = ("truth", "effects", bounded[0], "bounds"), f"truth.effects.{bounded[0]}.bounds"
        raise lines.error(
            where if inline else ("truth",),
            field if inline else "truth",
            "the truth is one fixed model: [calibrate] and effect bounds are not allowed in it",
        )
    return model, source, table


def _inline_model(raw: dict, lines: TomlLines, design_path: Path) -> ModelSpec:
    """``modelspec.load_model`` on the [truth] table of the design (the design's lines)."""
    mapped = _Mapped(lines, lambda p: ("truth", *p), prefix="truth.")
    return modelspec.model_from_table(
        raw, mapped, design_path, f"{design_path} [truth]", "unknown key; the truth model takes"
    )


def _noise(raw, lines: TomlLines) -> dict:
    if raw is None:
        return {name: DEFAULT_NOISE[name] for name in PAPER_OBSERVABLES}
    if not isinstance(raw, dict):
        raise lines.error(("noise",), "noise", "must be a table: [noise] observable = std")
    if not raw:
        raise lines.error(("noise",), "noise", 'no observables to measure: give observable = std (or "default")')
    out = {}
    for name, std in raw.items():
        where, field = ("noise", name), f"noise.{name}"
        if name not in OBSERVABLES:
            raise lines.error(where, field, f"unknown observable; known: {', '.join(OBSERVABLES)}")
        if std == "default":
            std = DEFAULT_NOISE[name]
        unit = OBSERVABLES[name].unit
        if isinstance(std, bool) or not isinstance(std, (int, float)) or not math.isfinite(std):
            raise lines.error(
                where, field, f'the measurement std ({unit}) must be a finite number or "default", got {std!r}'
            )
        if not std > 0:
            raise lines.error(
                where,
                field,
                f"the measurement std must be positive ({unit}), got {std!r}; for (almost) no noise give e.g. 1e-9",
            )
        out[name] = float(std)
    return out


def _truth_seeds(raw, lines: TomlLines) -> tuple:
    def fail(key, message):
        return lines.error((key,), key, f"truth seeds per experiment: {message}")

    if isinstance(raw, int) and not isinstance(raw, bool) and raw >= 1:
        return tuple(range(TRUTH_SEED_START, TRUTH_SEED_START + raw))
    return study_format._seeds(raw, fail)


# ------------------------------------------------------------------ writing a study
def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {value!r} as TOML")  # pragma: no cover - tomllib gives only these


def study_toml(design: Design) -> str:
    """The text of the study.toml the design gives (it names neither the design file nor the truth)."""
    out = [
        "# A synthetic study written by `jaxdem synthesize`: the measurements are simulated, with noise.",
        f"# The answer key ({TRUTH_FILE}, {RUNS_FOLDER}/) is beside this file: a diagnosis must not read it.",
        "",
        f"title = {_toml_value(design.title)}",
    ]
    if design.description:
        out.append(f"description = {_toml_value(design.description)}")
    if design.defaults:
        out += ["", "[defaults]"] + [f"{k} = {_toml_value(v)}" for k, v in design.defaults.items()]
    for entry in design.entries:
        out += ["", "[[experiment]]"] + [f"{k} = {_toml_value(v)}" for k, v in entry.items()]
    return "\n".join(out) + "\n"


def _number(x: float) -> str:
    return f"{x:.10g}"


def reported_std(noise_std: float, simulated_std: float | None, n_seeds: int) -> float:
    """The std written into measurements.csv: the whole uncertainty of the "measured" value.

    The value is the mean of ``n_seeds`` truth fills plus the noise, so it scatters about the
    truth's expected value by ``sqrt(noise² + s² / n)`` (s: the fills' std). A laboratory's
    std from replicates includes the fill-to-fill spread in the same way; leaving it out
    would make a diagnosis see the truth's own fill noise as misfit (false alarms).
    """
    spread = (simulated_std or 0.0) ** 2 / max(1, n_seeds) if n_seeds > 1 else 0.0
    return math.sqrt(noise_std**2 + spread)


def add_noise(noiseless: dict, noise: dict, noise_seed: int) -> dict:
    """``{(experiment id, observable): (measured, z)}`` from ``{experiment id: {observable: mean or None}}``.

    One standard normal per (experiment, observable) in the order of ``noiseless`` and ``noise``
    (drawn also where the mean is None: then the entry is None, and the other draws do not move).
    """
    rng = np.random.default_rng(noise_seed)
    out = {}
    for eid, means in noiseless.items():
        for name, std in noise.items():
            z = float(rng.standard_normal())
            mean = means.get(name)
            out[(eid, name)] = None if mean is None else (float(mean) + std * z, z)
    return out


def synthesize(
    design,
    out_dir,
    *,
    runs_dir=None,
    noise_seed: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Simulate the design's truth, add noise and write the study folder (module docstring).

    ``design``: a :class:`Design` or a design file; ``runs_dir``: where the truth's runs go
    (default ``out_dir/truth_runs``; complete runs of the same configuration are reused);
    ``noise_seed`` replaces the design's. Returns the content of ``truth.json`` plus ``study``
    (the loaded :class:`~jaxdem.study.format.Study`) and ``warnings``.
    """
    from ..io.results import provenance, write_json
    from .simulate import plan_experiment, run_plan

    if not isinstance(design, Design):
        design = load_design(design)
    if noise_seed is not None:
        if isinstance(noise_seed, bool) or not isinstance(noise_seed, int) or noise_seed < 0:
            raise ValueError(f"noise_seed must be an integer >= 0, got {noise_seed!r}")
        design = dataclasses.replace(design, noise_seed=noise_seed)
    out = Path(out_dir)
    if (out / "study.toml").exists() and not overwrite:
        raise FileExistsError(f"'{out}' already holds a study (study.toml); pass --overwrite to replace it")
    runs = Path(runs_dir) if runs_dir is not None else out / RUNS_FOLDER
    members = [{"label": "truth"}]
    # every experiment is planned and prepared (all checks, the fills) before the first run
    plans = [plan_experiment(e, design.truth, members, design.seeds) for e in design.experiments]
    warnings = list(dict.fromkeys(w for p in plans for w in p.warnings))
    results = {}
    for plan in plans:
        # --overwrite replaces truth runs of another configuration; the same one is reused or resumed
        results[plan.experiment.id] = run_plan(plan, runs, progress=progress, replace_stale=overwrite)

    noiseless, experiments = {}, {}
    for plan in plans:
        eid = plan.experiment.id
        rows = results[eid]
        noiseless[eid], observables = {}, {}
        for name in design.noise:
            values = [r[name] for r in rows]
            good = [v for v in values if v is not None]
            mean = float(np.mean(good)) if good else None
            std = float(np.std(good, ddof=1)) if len(good) > 1 else (0.0 if good else None)
            noiseless[eid][name] = mean
            observables[name] = {
                "noiseless_mean": mean,
                "simulated_std": std,
                "n_seeds": len(good),
                "values": values,
                "noise_std": design.noise[name],
            }
            if len(good) < len(values):
                warnings.append(
                    f"experiment '{eid}': {name} has no value for {len(values) - len(good)} of {len(values)} "
                    "truth seeds" + ("" if good else ": it is not measured")
                )
        experiments[eid] = {
            "conditions": plan.experiment.conditions(),
            "particle_count": plan.particle_count,
            "sample_mass_sim_g": 1e3 * plan.sample_mass_kg,
            "params_si": plan.members[0]["params"],
            "effects": plan.members[0]["effects"],
            "observables": observables,
        }
    measured = add_noise(noiseless, design.noise, design.noise_seed)
    rows_csv = []
    for (eid, name), value in measured.items():
        o = experiments[eid]["observables"][name]
        if value is None:
            o["measured"] = o["noise"] = o["z"] = None
            continue
        o["measured"], o["z"] = value
        o["noise"] = value[0] - o["noiseless_mean"]
        o["reported_std"] = reported_std(design.noise[name], o["simulated_std"], o["n_seeds"])
        unit = OBSERVABLES[name].unit
        rows_csv.append(f"{eid},{name},{_number(value[0])},{_number(o['reported_std'])},{unit}")
    if not rows_csv:
        raise StudyError(design.path, 0, "noise", "no simulated value to measure in any experiment")

    truth = {
        "note": (
            "The answer key of a synthetic study: a diagnosis must not read this file (nor the truth runs). "
            "measured = noiseless_mean + noise_std * z, z ~ N(0, 1) from numpy default_rng(noise_seed); "
            "the std written is reported_std = sqrt(noise_std^2 + simulated_std^2 / n_seeds)."
        ),
        "design": {
            "path": str(design.path),
            "sha256": design.sha256,
            "title": design.title,
            "factors": design.factors,
        },
        "truth": {
            "source": design.truth_source,
            "model": design.truth_table,
            "parameters_si": design.truth.parameters,
            "material_parameters_si": design.truth.material_parameters,
            "effects": {
                n: {"strength": e.strength, "options": dict(e.options)} for n, e in design.truth.effects.items()
            },
            "strengths": design.truth.strengths(),
            "hidden_effects": [n for n, e in design.truth.effects.items() if e.strength != 0.0],
            "rolling": design.truth.rolling,
            "contact_variant": design.truth.contact_variant,
            "dtype": design.truth.dtype,
            "plugins": list(design.truth.plugins),
        },
        "seeds": list(design.seeds),
        "noise_seed": design.noise_seed,
        "noise_std": dict(design.noise),
        "noiseless_means": noiseless,
        "experiments": experiments,
        "runs": str(runs),
        "warnings": warnings,
        "versions": provenance()["versions"],
    }
    out.mkdir(parents=True, exist_ok=True)
    for name in ("study.toml", "measurements.csv"):  # a half-replaced study must not look complete
        (out / name).unlink(missing_ok=True)
    write_json(out / TRUTH_FILE, truth)
    header = [
        "# Simulated measurements (truth + Gaussian noise; std = sqrt(noise std^2 + truth fill spread^2 / fills))."
        " Written by jaxdem synthesize.",
        "experiment,observable,value,std,unit",
    ]
    (out / "measurements.csv").write_text("\n".join(header + rows_csv) + "\n", encoding="utf-8")
    (out / "study.toml").write_text(study_toml(design), encoding="utf-8")
    study = load_study(out)  # what a diagnosis will read: it must load
    return {**truth, "study": study, "warnings": warnings}


def truth_path(study_dir) -> Path:
    """Where the answer key of a synthetic study lies (for scoring a diagnosis, never for making one)."""
    return Path(study_dir) / TRUTH_FILE


__all__ = [
    "DEFAULT_NOISE",
    "Design",
    "TRUTH_FILE",
    "add_noise",
    "load_design",
    "shipped_designs",
    "study_toml",
    "synthesize",
    "truth_path",
]
