"""The notebooks run top to bottom (small scenes: ``JAXDEM_NOTEBOOK_SMALL=1``) and are committed without outputs.

The kernel is this interpreter (``sys.executable``, the venv's python with its
ipykernel): a kernelspec written to a temporary folder that ``JUPYTER_PATH``
puts first, so no kernel has to be installed globally and a ``python3``
kernelspec elsewhere on the machine cannot pick another python.
"""

import json
import sys
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
KERNEL = "jaxdem-test-python"


@pytest.fixture
def kernel(tmp_path, monkeypatch):
    spec = tmp_path / "jupyter" / "kernels" / KERNEL
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    (spec / "kernel.json").write_text(json.dumps({"argv": argv, "display_name": KERNEL, "language": "python"}))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("JAXDEM_NOTEBOOK_SMALL", "1")
    return KERNEL


def test_notebooks_are_committed_without_outputs():
    import nbformat

    paths = sorted(NOTEBOOKS.glob("*.ipynb"))
    assert paths, "no notebooks"
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, f"{path.name}: clear the outputs"


def test_gradient_exploration_runs(kernel, tmp_path):
    """All three parts at 60 particles, 0.25 s (a few minutes on two cores)."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOKS / "gradient_exploration.ipynb", as_version=4)
    NotebookClient(nb, timeout=900, kernel_name=kernel, resources={"metadata": {"path": str(tmp_path)}}).execute()
    text = "\n".join(
        out.get("text", "") for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
    )
    assert "small scene" in text
    assert "cosine similarity (range-scaled)" in text and "targets (same sign" in text  # format_report
    assert "members in one batch" in text
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) == 2  # the sensitivity bars and the slices


@pytest.mark.slow
def test_missing_effect_walkthrough_runs(kernel, tmp_path):
    """The whole workflow on the small hidden-air-drag study (slow: about 25 min on two cores).

    Checks that every step ran and printed its result; whether the diagnosis is right is checked
    by tests/test_hidden_effect.py on the same design.
    """
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOKS / "missing_effect_walkthrough.ipynb", as_version=4)
    NotebookClient(nb, timeout=3600, kernel_name=kernel, resources={"metadata": {"path": str(tmp_path)}}).execute()
    text = "\n".join(
        out.get("text", "") for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
    )
    assert "design small_air_drag (small scene)" in text
    assert "measured values" in text and "where the model fails:" in text
    assert "verdict:" in text and "answer key: hidden effects ['air_drag']" in text
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2  # parity plot and diagnosis ranking at least
