"""The README's plugin example works as documented."""

import importlib.util
from pathlib import Path

import pytest


def _load():
    path = Path(__file__).parent.parent / "examples" / "custom_effect.py"
    spec = importlib.util.spec_from_file_location("custom_effect", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_capillary_plugin_pulls_spheres_together_and_is_off_at_zero():
    example = _load()
    # no force at zero tension: two spheres at rest keep their 0.1 mm gap exactly (no other force acts)
    assert example.separation_after(0.0, steps=500) == pytest.approx(1e-4, rel=1e-9)
    # with σcosθ = 0.07 N/m the bridge force 2πR*σ = 4.4e-4 N closes a 0.1 mm gap between 2 mm spheres of
    # 17 mg in well under 8 ms (t = sqrt(2 d m* / F) ≈ 0.6 ms): they end in contact (gap <= 0)
    assert example.separation_after(0.07, steps=4000) <= 0.0
