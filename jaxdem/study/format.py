"""A study: experiments (``study.toml``) and what was measured in them (``measurements.csv``).

Contract: :func:`load_study` reads a study folder (or a shipped study by name,
e.g. ``"seed"``) and returns a :class:`Study`, or raises
:class:`~jaxdem.study.source.StudyError` naming the file, line and field of the
first bad input -- before anything is simulated. Everything a simulation needs
is checked here except what only a built particle set can tell (the engine's
own range checks run again in ``prepare``). Inside, lengths, masses and times
are SI (``Experiment``); measured values stay in their observable's unit
(``heap_height_mm`` in mm), converted from the file's ``unit`` column.
The file formats are documented in ``docs/study_format.md``.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
from pathlib import Path

from ..errors import ParameterError
from .observables import OBSERVABLES
from .source import StudyError, TomlLines, read_toml

SHIPPED = Path(__file__).resolve().parent.parent / "data" / "studies"

# user key -> (SI attribute, factor); required unless it has a default in OPTIONAL
REQUIRED = {
    "id": None,
    "material": None,
    "funnel_outlet_diameter_mm": ("outlet_diameter_m", 1e-3),
    "funnel_outlet_height_mm": ("outlet_height_m", 1e-3),
    "pad_diameter_mm": ("pad_diameter_m", 1e-3),
    "sample_mass_g": ("sample_mass_kg", 1e-3),
    "particle_radius_mm": ("particle_radius_m", 1e-3),
    "particle_radius_spread": ("radius_spread", 1.0),
    "duration_s": ("duration_s", 1.0),
}
OPTIONAL = {  # user key -> (SI attribute, factor, default in user units)
    "funnel_cone_angle_deg": ("cone_angle_deg", 1.0, 60.0),
    "funnel_top_diameter_mm": ("top_diameter_m", 1e-3, 150.0),
    "particle_density_kg_m3": ("particle_density_kg_m3", 1.0, None),
    "particle_count": ("particle_count", 1, None),
    "seeds": ("seeds", 1, 3),
    "settle_s": ("settle_s", 1.0, 0.3),
    "description": ("description", 1, ""),
}
# a custom material table: these (user keys, alternatives after "|") unless it names a ``base`` preset
MATERIAL_REQUIRED = (
    "poisson",
    "shear_modulus_MPa|shear_modulus_Pa",
    "restitution",
    "static_friction",
    "rolling_friction",
    "jkr_surface_energy_J_m2|surface_energy_J_m2",
    "bulk_density_kg_m3",
)
CSV_COLUMNS = ("experiment", "observable", "value", "std", "unit")
CSV_OPTIONAL_COLUMNS = ("note",)
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")  # used as a folder name


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One funnel test (SI units). ``material`` is what ``AorConfig.material`` gets: a preset name
    (with ``material_values`` overriding it) or a custom material's name (``material_values`` complete)."""

    id: str
    material: str
    material_values: dict | None
    material_label: str
    outlet_diameter_m: float
    outlet_height_m: float
    pad_diameter_m: float
    cone_angle_deg: float
    top_diameter_m: float
    sample_mass_kg: float
    particle_radius_m: float
    radius_spread: float
    particle_density_kg_m3: float | None
    particle_count: int | None
    duration_s: float
    settle_s: float
    seeds: tuple
    description: str = ""
    file: str = ""
    line: int = 0  # of its [[experiment]] header
    lines: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)  # user key -> line

    def geometry(self):
        from ..funnel.geometry import FunnelGeometry

        return FunnelGeometry(
            outlet_diameter_m=self.outlet_diameter_m,
            outlet_height_m=self.outlet_height_m,
            pad_diameter_m=self.pad_diameter_m,
            cone_angle_deg=self.cone_angle_deg,
            top_diameter_m=self.top_diameter_m,
        )

    def conditions(self) -> dict:
        """The experimental conditions in user units (what residuals are plotted against)."""
        return {
            "material": self.material_label,
            "funnel_outlet_diameter_mm": 1e3 * self.outlet_diameter_m,
            "funnel_outlet_height_mm": 1e3 * self.outlet_height_m,
            "pad_diameter_mm": 1e3 * self.pad_diameter_m,
            "funnel_cone_angle_deg": self.cone_angle_deg,
            "funnel_top_diameter_mm": 1e3 * self.top_diameter_m,
            "sample_mass_g": 1e3 * self.sample_mass_kg,
            "particle_radius_mm": 1e3 * self.particle_radius_m,
            "particle_radius_spread": self.radius_spread,
        }

    def error(self, field: str, message: str) -> StudyError:
        """An error at the line of ``field`` (a user key) in this experiment, or at its header."""
        return StudyError(self.file, self.lines.get(field, self.line), field, message)


@dataclasses.dataclass(frozen=True)
class Measurement:
    """One measured quantity of one experiment, in its observable's unit; ``n_replicates`` is 1 when
    the file gave the std, else the number of replicate rows (mean and sample std computed)."""

    experiment: str
    observable: str
    value: float
    std: float
    n_replicates: int
    lines: tuple

    @property
    def unit(self) -> str:
        return OBSERVABLES[self.observable].unit


@dataclasses.dataclass(frozen=True)
class Study:
    path: Path
    title: str
    experiments: tuple
    measurements: tuple
    warnings: tuple = ()

    def experiment(self, experiment_id: str) -> Experiment:
        for e in self.experiments:
            if e.id == experiment_id:
                return e
        raise KeyError(f"no experiment '{experiment_id}' in {self.path}")

    def measured(self, experiment_id: str) -> dict:
        """observable name -> :class:`Measurement` for one experiment."""
        return {m.observable: m for m in self.measurements if m.experiment == experiment_id}

    @property
    def n_measured(self) -> int:
        return len(self.measurements)


def resolve_study_path(path) -> Path:
    """A study folder, its study.toml, or the name of a shipped study (``seed``)."""
    p = Path(path)
    if p.is_file() and p.name == "study.toml":
        return p.parent
    if not p.exists() and (SHIPPED / str(path) / "study.toml").is_file():
        return SHIPPED / str(path)
    return p


def load_study(path) -> Study:
    folder = resolve_study_path(path)
    if not folder.is_dir():
        shipped = sorted(d.name for d in SHIPPED.iterdir() if (d / "study.toml").is_file()) if SHIPPED.is_dir() else []
        raise StudyError(folder, 0, "", f"no such study folder (shipped studies: {', '.join(shipped) or 'none'})")
    data, lines = read_toml(folder / "study.toml")
    experiments, warnings = _experiments(data, lines)
    measurements = _measurements(folder / "measurements.csv", {e.id for e in experiments})
    measured_ids = {m.experiment for m in measurements}
    for e in experiments:
        if e.id not in measured_ids:
            warnings.append(f"experiment '{e.id}' has no measurements: it is simulated but not compared")
    return Study(folder, str(data.get("title", folder.name)), tuple(experiments), tuple(measurements), tuple(warnings))


# ------------------------------------------------------------------ study.toml
def _experiments(data: dict, lines: TomlLines) -> tuple[list, list]:
    unknown = set(data) - {"title", "description", "defaults", "experiment"}
    if unknown:
        key = sorted(unknown)[0]
        raise lines.error((key,), key, "unknown top-level key; allowed: title, description, [defaults], [[experiment]]")
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        raise lines.error(("defaults",), "defaults", "must be a table: [defaults]")
    for key in defaults:
        if key == "id" or (key not in REQUIRED and key not in OPTIONAL):
            raise lines.error(("defaults", key), key, _unknown_key_message(key))
    entries = data.get("experiment")
    if entries is None or (isinstance(entries, list) and not entries):
        raise lines.error(("experiment",), "experiment", "the study has no experiments: add [[experiment]] tables")
    if not isinstance(entries, list):
        raise lines.error(("experiment",), "experiment", "write experiments as [[experiment]] tables")
    experiments, seen, warnings = [], {}, []
    for k, entry in enumerate(entries):
        e = _experiment(k, {**defaults, **entry}, set(entry), lines)
        if e.id in seen:
            raise e.error("id", f"duplicate experiment id '{e.id}' (first at line {seen[e.id]})")
        seen[e.id] = e.lines.get("id", e.line)
        warnings += _check_experiment(e)
        experiments.append(e)
    return experiments, warnings


def _unknown_key_message(key: str) -> str:
    known = ", ".join([k for k in REQUIRED] + list(OPTIONAL))
    return f"unknown key; experiment keys are {known}"


def _experiment(k: int, entry: dict, own: set, lines: TomlLines) -> Experiment:
    def at(key):  # where the key is written: in this experiment, else in [defaults]
        return lines.line("experiment", k, key) if key in own else lines.line("defaults", key)

    header = lines.line("experiment", k)
    file = str(lines.path)
    where = {key: at(key) for key in entry}

    def fail(key, message):
        return StudyError(file, where.get(key, header), key, message)

    for key in entry:
        if key not in REQUIRED and key not in OPTIONAL:
            raise fail(key, _unknown_key_message(key))
    missing = [key for key in REQUIRED if key not in entry]
    if missing:
        raise StudyError(file, header, missing[0], f"required key missing in experiment {k + 1}")
    eid = entry["id"]
    if not isinstance(eid, str) or not _ID.match(eid):
        raise fail("id", f"must be a name of letters, digits, '_', '-' or '.' (used as a folder name), got {eid!r}")
    values = {}
    for key, spec in REQUIRED.items():
        if spec is None:
            continue
        values[spec[0]] = _number(entry[key], key, fail) * spec[1]
    for key, (attr, factor, default) in OPTIONAL.items():
        raw = entry.get(key, default)
        if key == "description":
            if not isinstance(raw, str):
                raise fail(key, f"must be a string, got {raw!r}")
            values[attr] = raw
        elif key == "seeds":
            values[attr] = _seeds(raw, fail)
        elif key == "particle_count":
            if raw is not None and (not isinstance(raw, int) or isinstance(raw, bool) or raw < 2):
                raise fail(key, f"must be an integer >= 2, got {raw!r}")
            values[attr] = raw
        else:
            values[attr] = None if raw is None else _number(raw, key, fail) * factor
    for key in (
        "funnel_outlet_diameter_mm",
        "funnel_outlet_height_mm",
        "pad_diameter_mm",
        "sample_mass_g",
        "particle_radius_mm",
        "duration_s",
        "funnel_top_diameter_mm",
        "particle_density_kg_m3",
    ):
        attr = REQUIRED[key][0] if key in REQUIRED else OPTIONAL[key][0]
        if values[attr] is not None and not values[attr] > 0:
            raise fail(key, f"must be positive, got {entry.get(key)!r}")
    if not 0 <= values["radius_spread"] < 1:
        raise fail("particle_radius_spread", f"relative half-spread must lie in [0, 1), got {values['radius_spread']}")
    if values["settle_s"] < 0:
        raise fail("settle_s", f"must be >= 0, got {values['settle_s']}")
    material, material_values, label = _material(entry["material"], eid, k, lines, where.get("material", header), own)
    return Experiment(
        id=eid,
        material=material,
        material_values=material_values,
        material_label=label,
        file=file,
        line=header,
        lines=where,
        **values,
    )


def _number(value, key, fail) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise fail(key, f"must be a finite number, got {value!r}")
    return float(value)


def _seeds(raw, fail) -> tuple:
    if isinstance(raw, int) and not isinstance(raw, bool):
        if raw < 1:
            raise fail("seeds", f"must be >= 1 (a count) or a list of seeds, got {raw}")
        return tuple(range(raw))
    if isinstance(raw, list) and raw and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in raw):
        if len(set(raw)) != len(raw):
            raise fail("seeds", f"repeats a seed: {raw}")
        return tuple(raw)
    raise fail("seeds", f"must be a count (integer >= 1) or a list of distinct integers >= 0, got {raw!r}")


def _material(raw, eid: str, k: int, lines: TomlLines, line: int, own: set):
    from ..cli import PARAM_KEYS
    from ..materials import MATERIALS
    from ..params import check_range

    file = str(lines.path)
    if isinstance(raw, str):
        if raw not in MATERIALS:
            raise StudyError(
                file,
                line,
                "material",
                f"unknown preset '{raw}'; presets are {', '.join(MATERIALS)} "
                "(or give a [experiment.material] table of parameters)",
            )
        return raw, None, raw
    if not isinstance(raw, dict):
        raise StudyError(file, line, "material", f"must be a preset name or a table, got {raw!r}")

    def at(key):
        table = ("experiment", k, "material") if "material" in own else ("defaults", "material")
        return lines.line(*table, key)

    values = {}
    for key, value in raw.items():
        if key in ("base", "name"):
            continue
        if key == "bulk_density_kg_m3":
            si, factor = key, 1.0
        elif key in PARAM_KEYS:
            si, factor = PARAM_KEYS[key]
        else:
            known = ", ".join(["base", "name", "bulk_density_kg_m3", *PARAM_KEYS])
            raise StudyError(file, at(key), f"material.{key}", f"unknown key; material keys are {known}")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise StudyError(file, at(key), f"material.{key}", f"must be a number, got {value!r}")
        if si in values:
            raise StudyError(file, at(key), f"material.{key}", f"gives '{si}' a second time")
        try:
            check_range(si.removeprefix("wall_") if si != "bulk_density_kg_m3" else "density", float(value) * factor)
        except ParameterError as e:
            raise StudyError(file, at(key), f"material.{key}", str(e)) from None
        values[si] = float(value) * factor
    base = raw.get("base")
    name = raw.get("name")
    if name is not None and not isinstance(name, str):
        raise StudyError(file, at("name"), "material.name", f"must be a string, got {name!r}")
    if base is not None:
        if base not in MATERIALS:
            raise StudyError(
                file, at("base"), "material.base", f"unknown preset {base!r}; presets are {', '.join(MATERIALS)}"
            )
        if "bulk_density_kg_m3" in values and base == "mixture":
            raise StudyError(
                file,
                at("bulk_density_kg_m3"),
                "material.bulk_density_kg_m3",
                "the mixture has two components with their own bulk densities: it cannot be overridden",
            )
        return base, values, name or f"{base} (modified)"
    for required in MATERIAL_REQUIRED:
        options = required.split("|")
        if not any(o in raw for o in options):
            raise StudyError(
                file,
                at(options[0]),
                f"material.{options[0]}",
                "required for a material table without 'base' (a preset to start from)",
            )
    name = name or f"{eid}-material"
    if name in MATERIALS:
        raise StudyError(
            file,
            at("name"),
            "material.name",
            f"'{name}' is a preset's name; to modify the preset write base = \"{name}\"",
        )
    return name, values, name


def _check_experiment(e: Experiment) -> list:
    """What can be checked without a particle set: the scene, the particles, the Beverloo duration.
    Returns warnings (none yet: the scene's come from ``prepare``)."""
    from ..funnel.experiment import AorConfig, beverloo_discharge_time, particle_budget, resolve_material

    geometry = e.geometry()
    if e.pad_diameter_m < e.outlet_diameter_m:
        raise e.error("pad_diameter_mm", "the pad is smaller than the funnel outlet: no heap can form")
    if e.top_diameter_m <= e.outlet_diameter_m:
        raise e.error("funnel_top_diameter_mm", "must exceed the outlet diameter")
    if not 0 < e.cone_angle_deg < 180:
        raise e.error("funnel_cone_angle_deg", f"included angle must lie in (0, 180), got {e.cone_angle_deg}")
    try:
        # errors only: prepare() gives the warnings, with the radii of the actual particle set
        geometry.validate(max_particle_radius_m=e.particle_radius_m * (1 + e.radius_spread))
        config = AorConfig(
            material=e.material,
            members=[{}],
            material_values=e.material_values,
            particle_radius_m=e.particle_radius_m,
            particle_density_kg_m3=e.particle_density_kg_m3,
            sample_mass_kg=e.sample_mass_kg,
            n_particles=e.particle_count,
            radius_spread=e.radius_spread,
        )
        mat = resolve_material(config)
        n, mass = particle_budget(config, mat)
    except ParameterError as err:
        field = "particle_density_kg_m3" if "particle_density" in str(err) else "material"
        raise e.error(field, str(err)) from None
    if n < 2:
        raise e.error("particle_radius_mm", f"gives {n} particle(s) for the sample mass: need at least 2")
    t = beverloo_discharge_time(geometry, mat.bulk_density, mass, 2 * e.particle_radius_m)
    if e.duration_s < t:
        raise e.error(
            "duration_s",
            f"{e.duration_s:g} s is shorter than the estimated discharge time {t:.3g} s (Beverloo correlation): "
            "the heap would not be complete",
        )
    return []


# ------------------------------------------------------------ measurements.csv
def _measurements(path: Path, experiment_ids: set) -> list:
    if not path.is_file():
        raise StudyError(path, 0, "", "file does not exist (a study needs study.toml and measurements.csv)")
    with open(path, newline="", encoding="utf-8-sig") as f:
        rows = list(_csv_rows(f))
    if not rows:
        raise StudyError(path, 1, "", "empty file: expected a header row " + ",".join(CSV_COLUMNS))
    header_line, header = rows[0]
    names = [h.strip() for h in header]
    for column in CSV_COLUMNS:
        if column not in names:
            raise StudyError(
                path, header_line, column, f"missing column; the header must name {', '.join(CSV_COLUMNS)}"
            )
    for column in names:
        if column not in CSV_COLUMNS and column not in CSV_OPTIONAL_COLUMNS:
            raise StudyError(
                path,
                header_line,
                column or "(empty)",
                f"unknown column; columns are {', '.join(CSV_COLUMNS + CSV_OPTIONAL_COLUMNS)}",
            )
    if len(set(names)) != len(names):
        raise StudyError(path, header_line, "", "a column is named twice")
    if len(rows) == 1:
        raise StudyError(path, header_line, "", "no measurements: the file has a header but no data rows")
    given: dict = {}  # (experiment, observable) -> [(line, value, std or None)]
    for line, cells in rows[1:]:
        if len(cells) != len(names):
            raise StudyError(path, line, "", f"{len(cells)} cells, the header has {len(names)}")
        row = {n: c.strip() for n, c in zip(names, cells, strict=True)}
        eid, obs = row["experiment"], row["observable"]
        if eid not in experiment_ids:
            raise StudyError(
                path,
                line,
                "experiment",
                f"unknown experiment id '{eid}'; study.toml has {', '.join(sorted(experiment_ids))}",
            )
        if obs not in OBSERVABLES:
            raise StudyError(path, line, "observable", f"unknown observable '{obs}'; known: {', '.join(OBSERVABLES)}")
        units = OBSERVABLES[obs].units
        if row["unit"] not in units:
            raise StudyError(
                path, line, "unit", f"unit '{row['unit']}' is not allowed for {obs}; use {', '.join(units)}"
            )
        factor = units[row["unit"]]
        value = _csv_number(row["value"], path, line, "value") * factor
        std = None
        if row["std"] != "":
            std = _csv_number(row["std"], path, line, "std") * factor
            if not std > 0:
                raise StudyError(
                    path,
                    line,
                    "std",
                    "must be positive (a zero uncertainty makes every difference infinitely significant)",
                )
        entries = given.setdefault((eid, obs), [])
        for other_line, _, other_std in entries:
            if std is not None or other_std is not None:
                raise StudyError(
                    path,
                    line,
                    "std",
                    f"duplicate: {eid} / {obs} is already given at line "
                    f"{other_line}; give one row with a std, or several replicate rows without",
                )
        entries.append((line, value, std))
    out = []
    for (eid, obs), entries in given.items():
        lines_ = tuple(e[0] for e in entries)
        if entries[0][2] is not None:
            out.append(Measurement(eid, obs, entries[0][1], entries[0][2], 1, lines_))
            continue
        if len(entries) < 2:
            raise StudyError(
                path,
                lines_[0],
                "std",
                f"missing for {eid} / {obs}, and no replicate rows: give the "
                "std, or at least two replicate rows (mean and sample std are computed)",
            )
        values = [e[1] for e in entries]
        mean = sum(values) / len(values)
        std = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
        if not std > 0:
            raise StudyError(
                path,
                lines_[0],
                "value",
                f"all {len(values)} replicates of {eid} / {obs} are equal: "
                "their sample std is 0; give the measurement uncertainty as std",
            )
        out.append(Measurement(eid, obs, mean, std, len(values), lines_))
    return out


def _csv_rows(f):
    """(line number, cells) of the non-blank, non-comment rows ('#' in the first cell starts a comment)."""
    reader = csv.reader(f)
    start = 1
    for cells in reader:
        line, start = start, reader.line_num + 1
        if not cells or all(c.strip() == "" for c in cells) or cells[0].lstrip().startswith("#"):
            continue
        yield line, cells


def _csv_number(text: str, path, line, field) -> float:
    try:
        value = float(text)
    except ValueError:
        raise StudyError(path, line, field, f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise StudyError(path, line, field, f"not a finite number: {text!r}")
    return value
