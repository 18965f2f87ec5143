"""A model to compare with a study (``model.toml``): base parameters, effects, calibrated parameters.

Contract: :func:`load_model` reads a model file (``None``: the empty model --
each material's preset values, no effects) into a :class:`ModelSpec`, or raises
:class:`~jaxdem.study.source.StudyError` naming file, line and field. Values
are SI inside (``shear_modulus_MPa = 6`` becomes ``shear_modulus = 6e6``).
Parameter names are the engine's SI keys (``static_friction``,
``shear_modulus``, ``wall_static_friction`` ...); effect strengths are named
``effects.<name>`` in :meth:`ModelSpec.free_parameters` so that a calibrator
can treat both alike (:meth:`ModelSpec.member` turns such a flat dict back
into a member). Precedence for one experiment's member: material (preset or
table) < ``[parameters]`` < ``[parameters.<material>]`` < the member's
``params``; effect strengths: ``[effects.X] strength`` < the member's
``effects``. The format is documented in ``docs/study_format.md``.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import math
import sys
from pathlib import Path

from ..errors import ParameterError
from . import catalog
from .source import TomlLines, read_toml

ROLLING = ("constant_torque", "epsd", "none")
CONTACT_VARIANTS = ("jaxdem", "liggghts")  # jaxdem.contact.law.CONTACT_VARIANTS (tested equal; no jax import here)
DTYPES = ("float32", "float64")
_IMPORTED: dict = {}  # plug-in source -> names it registered (a file registers its effects once per process)


@dataclasses.dataclass(frozen=True)
class EffectSetting:
    name: str
    strength: float
    bounds: tuple | None = None  # (low, high): calibrated
    options: dict = dataclasses.field(default_factory=dict)  # other engine-effect parameters (SI)


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    parameters: dict = dataclasses.field(default_factory=dict)  # SI key -> value, every experiment
    material_parameters: dict = dataclasses.field(default_factory=dict)  # material -> {SI key: value}
    calibrate: dict = dataclasses.field(default_factory=dict)  # SI key -> (low, high)
    effects: dict = dataclasses.field(default_factory=dict)  # name -> EffectSetting (file order)
    rolling: str = "constant_torque"
    contact_variant: str = "jaxdem"
    dtype: str = "float32"
    plugins: tuple = ()
    plugin_effects: tuple = ()  # names of the effects the plug-ins registered (candidates of a diagnosis)
    path: str | None = None

    def free_parameters(self) -> dict:
        """Calibrated parameters: SI key or ``effects.<name>`` -> (low, high)."""
        out = dict(self.calibrate)
        out.update({f"effects.{n}": e.bounds for n, e in self.effects.items() if e.bounds is not None})
        return out

    @property
    def n_calibrated(self) -> int:
        return len(self.free_parameters())

    def base_params(self, material: str) -> dict:
        """The model's parameter overrides for one material (SI)."""
        return {**self.parameters, **self.material_parameters.get(material, {})}

    def strengths(self) -> dict:
        return {n: e.strength for n, e in self.effects.items()}

    def identity(self) -> dict:
        """Everything that decides what the model simulates, JSON-able: what a checkpoint of a job on it
        is keyed on (its path alone is not enough: a model edited in place, or built in code with
        :meth:`with_effect`, keeps the path of the file it came from, or None)."""
        return {
            "parameters": self.parameters,
            "material_parameters": self.material_parameters,
            "calibrate": {k: list(v) for k, v in self.calibrate.items()},
            "effects": {
                n: {
                    "strength": e.strength,
                    "bounds": None if e.bounds is None else list(e.bounds),
                    "options": e.options,
                }
                for n, e in self.effects.items()
            },
            "rolling": self.rolling,
            "contact_variant": self.contact_variant,
            "dtype": self.dtype,
            "plugins": [str(p) for p in self.plugins],
        }

    def options(self) -> dict:
        return {n: dict(e.options) for n, e in self.effects.items()}

    def engine_effects(self) -> dict:
        """Engine effects the model needs, with their options, for ``AorConfig.effects`` (strength 0)."""
        out = {}
        for name, setting in self.effects.items():
            entry = catalog.get_entry(name)
            if entry.engine_effect:
                out[entry.engine_effect] = {**out.get(entry.engine_effect, {}), **setting.options}
        return out

    def member(self, values: dict | None = None, label: str | None = None) -> dict:
        """A member dict from a flat {free parameter name: value} (names as in :meth:`free_parameters`)."""
        params, effects = {}, {}
        for key, value in (values or {}).items():
            if key.startswith("effects."):
                name = key[len("effects.") :]
                if name not in self.effects:
                    raise KeyError(f"'{key}': effect '{name}' is not in the model ({', '.join(self.effects)})")
                effects[name] = float(value)
            else:
                params[key] = float(value)
        out = {"params": params, "effects": effects}
        if label is not None:
            out["label"] = label
        return out

    def with_effect(self, name: str, strength: float = 0.0, bounds: tuple | None = None, **options) -> ModelSpec:
        """A copy with one more (or a replaced) effect -- e.g. a candidate at strength 0 for diagnosis."""
        catalog.get_entry(name)
        effects = dict(self.effects)
        effects[name] = EffectSetting(name, float(strength), bounds, dict(options))
        return dataclasses.replace(self, effects=effects)


def _param_keys():
    from ..cli import PARAM_KEYS

    return PARAM_KEYS


def load_model(path=None) -> ModelSpec:
    if path is None:
        return ModelSpec()
    path = Path(path)
    data, lines = read_toml(path)
    return model_from_table(data, lines, path, str(path), "unknown top-level key; allowed:")


MODEL_KEYS = {"description", "plugins", "parameters", "calibrate", "effects", "settings"}


def model_from_table(data: dict, lines, base_path: Path, label: str, unknown: str) -> ModelSpec:
    """A model from a parsed table (a model file, or a design's inline [truth]); ``lines`` maps keys to
    lines for the errors, ``base_path`` anchors plug-in paths, ``unknown`` starts the unknown-key message."""
    for key in data:
        if key not in MODEL_KEYS:
            raise lines.error((key,), key, f"{unknown} {', '.join(sorted(MODEL_KEYS))}")
    plugins, plugin_effects = _plugins(data.get("plugins", []), base_path, lines)
    parameters, per_material = _parameters(data.get("parameters", {}), lines)
    calibrate = _calibrate(data.get("calibrate", {}), lines)
    effects = _effects(data.get("effects", {}), lines)
    settings = data.get("settings", {})
    if not isinstance(settings, dict):
        raise lines.error(("settings",), "settings", "must be a table")
    for key, value in settings.items():
        choices = {"rolling": ROLLING, "contact_variant": CONTACT_VARIANTS, "dtype": DTYPES}.get(key)
        if choices is None:
            raise lines.error(
                ("settings", key), f"settings.{key}", "unknown key; settings are rolling, contact_variant, dtype"
            )
        if value not in choices:
            raise lines.error(("settings", key), f"settings.{key}", f"must be one of {', '.join(choices)}")
    return ModelSpec(
        parameters=parameters,
        material_parameters=per_material,
        calibrate=calibrate,
        effects=effects,
        rolling=settings.get("rolling", "constant_torque"),
        contact_variant=settings.get("contact_variant", "jaxdem"),
        dtype=settings.get("dtype", "float32"),
        plugins=plugins,
        plugin_effects=plugin_effects,
        path=label,
    )


def _plugins(raw, path: Path, lines: TomlLines) -> tuple[tuple, tuple]:
    """Import plug-in modules (dotted names) or files (paths relative to the model file) once each;
    returns the sources and the names of the effects they registered (or re-registered)."""
    from ..effects import REGISTRY

    if not isinstance(raw, list) or not all(isinstance(p, str) for p in raw):
        raise lines.error(("plugins",), "plugins", "must be a list of module names or .py file paths")
    names: list = []
    for source in raw:
        key = str((path.parent / source).resolve()) if source.endswith(".py") else source
        if key not in _IMPORTED:
            before = dict(REGISTRY)
            try:
                if source.endswith(".py"):
                    file = Path(key)
                    if not file.is_file():
                        raise FileNotFoundError(f"no file {file}")
                    name = f"jaxdem_plugin_{abs(hash(str(file)))}"
                    spec = importlib.util.spec_from_file_location(name, file)
                    module = importlib.util.module_from_spec(spec)
                    sys.modules[name] = module
                    spec.loader.exec_module(module)
                else:
                    importlib.import_module(source)
            except Exception as e:  # any failure of a user's file is an input error at this line
                raise lines.error(
                    ("plugins",), "plugins", f"cannot import '{source}': {type(e).__name__}: {e}"
                ) from None
            _IMPORTED[key] = tuple(n for n, effect in REGISTRY.items() if before.get(n) is not effect)
        names += [n for n in _IMPORTED[key] if n not in names]
    return tuple(raw), tuple(names)


def _si_value(key: str, value, lines: TomlLines, where: tuple, field: str) -> tuple[str, float]:
    from ..params import check_range

    keys = _param_keys()
    if key not in keys:
        raise lines.error(where, field, f"unknown parameter; known: {', '.join(keys)}")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise lines.error(where, field, f"must be a finite number, got {value!r}")
    si, factor = keys[key]
    try:
        check_range(si.removeprefix("wall_"), float(value) * factor)
    except ParameterError as e:
        raise lines.error(where, field, str(e)) from None
    return si, float(value) * factor


def _parameters(raw, lines: TomlLines) -> tuple[dict, dict]:
    if not isinstance(raw, dict):
        raise lines.error(("parameters",), "parameters", "must be a table")
    common, per_material = {}, {}
    for key, value in raw.items():
        if isinstance(value, dict):  # [parameters.<material>]: only experiments of that material
            table = {}
            for sub, v in value.items():
                si, x = _si_value(sub, v, lines, ("parameters", key, sub), f"parameters.{key}.{sub}")
                table[si] = x
            per_material[key] = table
            continue
        si, x = _si_value(key, value, lines, ("parameters", key), f"parameters.{key}")
        if si in common:
            raise lines.error(("parameters", key), f"parameters.{key}", f"gives '{si}' a second time")
        common[si] = x
    return common, per_material


def _bounds(value, lines, where, field, convert=lambda x: x) -> tuple:
    ok = (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    )
    if not ok or not value[0] < value[1]:
        raise lines.error(where, field, f"bounds must be [low, high] with low < high, got {value!r}")
    return (convert(value[0]), convert(value[1]))


def _calibrate(raw, lines: TomlLines) -> dict:
    if not isinstance(raw, dict):
        raise lines.error(("calibrate",), "calibrate", "must be a table")
    out = {}
    keys = _param_keys()
    for key, value in raw.items():
        where, field = ("calibrate", key), f"calibrate.{key}"
        if key not in keys:
            raise lines.error(
                where,
                field,
                f"unknown parameter; known: {', '.join(keys)} (calibrate an effect "
                "with bounds = [low, high] in its [effects.<name>] table)",
            )
        si, factor = keys[key]
        lo, hi = _bounds(value, lines, where, field, lambda x, f=factor: float(x) * f)
        for bound in (lo, hi):
            try:
                from ..params import check_range

                check_range(si.removeprefix("wall_"), bound)
            except ParameterError as e:
                raise lines.error(where, field, str(e)) from None
        out[si] = (lo, hi)
    return out


def _effects(raw, lines: TomlLines) -> dict:
    if not isinstance(raw, dict):
        raise lines.error(("effects",), "effects", "must be tables: [effects.<name>]")
    out = {}
    for name, table in raw.items():
        where = ("effects", name)
        try:
            entry = catalog.get_entry(name)
        except KeyError as e:
            raise lines.error(where, f"effects.{name}", str(e.args[0])) from None
        if not isinstance(table, dict):
            raise lines.error(where, f"effects.{name}", "must be a table with strength = ... or bounds = [...]")
        engine_params = {}
        if entry.engine_effect:
            from ..effects import get_effect

            effect = get_effect(entry.engine_effect)
            engine_params = {k: v for k, v in effect.parameters.items() if k != effect.strength}
        strength, bounds, options = None, None, {}
        for key, value in table.items():
            field = f"effects.{name}.{key}"
            if key == "bounds":
                bounds = _bounds(value, lines, where + (key,), field, float)
            elif key == "strength" or key in engine_params:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise lines.error(where + (key,), field, f"must be a finite number, got {value!r}")
                if key == "strength":
                    strength = float(value)
                else:
                    options[key] = float(value)
            else:
                others = ", ".join(["strength", "bounds", *engine_params])
                raise lines.error(where + (key,), field, f"unknown key; '{name}' takes {others}")
        if strength is None:
            strength = 0.0
            if bounds is not None and not bounds[0] <= 0.0 <= bounds[1]:
                raise lines.error(
                    where,
                    f"effects.{name}.strength",
                    f"missing, and 0 (off) lies outside the bounds {list(bounds)}: give the starting strength",
                )
        if bounds is not None and not bounds[0] <= strength <= bounds[1]:
            raise lines.error(
                where + ("strength",),
                f"effects.{name}.strength",
                f"{strength:g} lies outside the bounds {list(bounds)}",
            )
        out[name] = EffectSetting(name, strength, bounds, options)
    return out
