"""TEMPORARY: re-exports until the functions move here from calibrate.diagnose."""

from .diagnose import _chi2 as point_chi2
from .diagnose import chi2_se, complete_runs

__all__ = ["chi2_se", "complete_runs", "point_chi2"]
