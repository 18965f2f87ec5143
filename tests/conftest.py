"""Test configuration: float64 available, warnings from our own code are errors.

Each test module states its tolerances and why next to the assertion.
"""

import os
import warnings

import matplotlib

matplotlib.use("Agg")
os.environ.setdefault("TQDM_DISABLE", "1")

import jaxdem  # noqa: E402,F401  (enables x64 and the XLA CPU flags before JAX starts)

warnings.filterwarnings("error", module="jaxdem")
