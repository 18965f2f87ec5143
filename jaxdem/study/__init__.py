"""Model vs measurement: studies of funnel experiments, models with effects, simulation and comparison.

``format`` reads a study folder (``study.toml`` + ``measurements.csv``) into a
:class:`Study`; ``modelspec`` reads ``model.toml`` into a :class:`ModelSpec`;
``catalog`` holds the candidate effects (one strength each, off at 0);
``simulate`` turns an experiment + model + members into one batched funnel run
and reads the observables off it; ``compare`` scores a model against a study and
``report`` writes the report. Errors in any input file are
:class:`StudyError` naming file, line and field. Formats: ``docs/study_format.md``.
"""

from .catalog import CATALOG, get_entry
from .format import Experiment, Measurement, Study, load_study
from .modelspec import EffectSetting, ModelSpec, load_model
from .observables import OBSERVABLES
from .source import StudyError

__all__ = [
    "CATALOG",
    "EffectSetting",
    "Experiment",
    "Measurement",
    "ModelSpec",
    "OBSERVABLES",
    "Study",
    "StudyError",
    "get_entry",
    "load_model",
    "load_study",
]
