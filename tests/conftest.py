"""Test configuration: float64 available, warnings from our own code are errors.

Each test module states its tolerances and why next to the assertion.
"""

import os
import warnings

import matplotlib

matplotlib.use("Agg")
os.environ.setdefault("TQDM_DISABLE", "1")
# one CPU device per test process: the suite already runs one xdist worker per core, and the small
# fixtures' expected outcomes were set on single-device rounding (a sharded batch differs in the last
# bits); tests/test_sharding.py runs its workers with the device counts it tests
os.environ.setdefault("JAXDEM_CPU_DEVICES", "1")

import jaxdem  # noqa: E402,F401  (enables x64 and the XLA CPU flags before JAX starts)
from jaxdem import compile_cache  # noqa: E402


def pytest_configure(config):
    """One compilation cache for the whole run: xdist workers and the CLI subprocesses of the tests
    inherit the folder through the environment, so a program compiled by one test is read back by the
    others (most of a small test's time is compiling). A fresh folder per run unless the user chose
    one, so the suite's timing does not depend on what an earlier run left behind."""
    if "JAXDEM_COMPILATION_CACHE" not in os.environ and not hasattr(config, "workerinput"):
        import tempfile

        config._jaxdem_cache = os.environ["JAXDEM_COMPILATION_CACHE"] = tempfile.mkdtemp(prefix="jaxdem-test-xla-")
    compile_cache.enable()  # every program, the small ones too, as the commands keep them


# Seconds each module's default tests took (session 33, `--durations=0` summed per module, 2 workers,
# fresh clone and empty cache: 2113 s of work in 1077 s of wall time): the longest go first, so no worker
# ends the run alone on a long module (xdist's default order, most tests first, left the whole-workflow
# test to the end in session 7). Modules not listed (under 30 s each) follow in collection order.
MODULE_SECONDS = {
    "test_hidden_effect.py": 447,
    "test_calibrate.py": 444,
    "test_wall_lists.py": 279,
    "test_sharding.py": 177,
    "test_engine_physics.py": 131,
    "test_half_list.py": 121,
    "test_aor_experiment.py": 114,
    "test_notebooks.py": 91,
    "test_verify.py": 76,
    "test_mesh_walls.py": 65,
    "test_synthetic.py": 48,
    "test_rebuild_criterion.py": 39,
}


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: -MODULE_SECONDS.get(item.path.name, 0))  # stable: order within a module kept


def pytest_unconfigure(config):
    made = getattr(config, "_jaxdem_cache", None)
    if made:
        import shutil

        shutil.rmtree(made, ignore_errors=True)


warnings.filterwarnings("error", module="jaxdem")
