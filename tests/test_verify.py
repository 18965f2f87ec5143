"""The verification benchmarks (jaxdem.verify.benchmarks) at quick sizes, and the report contract.

Every row carries its own tolerance and the reason for it (``row["why"]``); a test
here asserts that all rows of a case pass. The invariance and gradient cases run
in tests/test_engine_physics.py.
"""

from __future__ import annotations

import functools
import json
import re

import pytest

from jaxdem.verify import benchmarks as B
from jaxdem.verify.report import REQUIRED_KEYS, format_table, write_json

VERIFY_CASES = (
    "chung_ooi_1",
    "chung_ooi_2",
    "chung_ooi_3_and_4",
    "chung_ooi_7",
    "chung_ooi_8",
    "jkr_law",
    "jkr_wall",
    "energy_conservation",
    "rolling_constant_torque",
    "rolling_epsd",
    "air_drag",
)
PHYSICS_CASES = ("invariances", "skin_invariance", "law_nan_free", "gradients")  # test_engine_physics.py


@functools.cache
def case_rows(name: str) -> tuple:
    """Rows of one case at quick sizes, computed once per test session."""
    return tuple(dict(B.cases(quick=True))[name]())


def test_cases_are_all_covered():
    # exact: every case of run_verification is exercised by one of the two test files
    assert set(VERIFY_CASES) | set(PHYSICS_CASES) == {name for name, _ in B.cases(quick=True)}


@pytest.mark.parametrize("name", VERIFY_CASES)
def test_case_rows_pass(name):
    # tolerance: each row's own (stated in its "why"); known engine issues are tested separately
    rows = case_rows(name)
    assert rows, f"case {name} returned no rows"
    failed = [r for r in rows if not r["passed"]]
    assert not failed, "\n" + format_table(failed) + "\n" + "\n".join(r["why"] for r in failed)


def test_row_contract_and_json(tmp_path):
    rows = [r for name in VERIFY_CASES for r in case_rows(name)]
    path = write_json(rows, tmp_path / "verify.json")
    data = json.loads(path.read_text())
    assert isinstance(data, list) and len(data) == len(rows)
    for obj in data:
        assert set(REQUIRED_KEYS) <= set(obj), obj
        assert isinstance(obj["passed"], bool)
        for key in ("simulated", "reference", "rel_error", "tolerance"):
            assert isinstance(obj[key], (float, int, str)), (key, obj)
        assert isinstance(obj["why"], str) and obj["why"]
    tests = {obj["test"] for obj in data}
    assert {f"chung_ooi_{k}" for k in (1, 2, 3, 4, 7, 8)} <= tests
    assert {"jkr_pull_off", "jkr_zero_load_radius"} <= tests
    assert all(t.startswith(("chung_ooi_", "jkr", "energy", "rolling", "air_drag")) for t in tests)
    # tests 1 and 2: "<material> <quantity>" with the three Hertz quantities per material
    pattern = re.compile(r"^([a-z_]+) (peak_force_N|peak_overlap_m|contact_duration_s)$")
    for k, materials in ((1, {"glass", "limestone"}), (2, {"aluminium_alloy", "magnesium_alloy"})):
        found = {}
        for obj in data:
            if obj["test"] == f"chung_ooi_{k}":
                m = pattern.match(obj["quantity"])
                assert m, obj["quantity"]
                found.setdefault(m.group(1), set()).add(m.group(2))
        assert set(found) == materials
        assert all(q == {"peak_force_N", "peak_overlap_m", "contact_duration_s"} for q in found.values())


def test_format_table():
    rows = [
        B.row("t_ok", "a quantity", 1.0, 1.0 + 1e-9, 1e-6, "why"),
        B.row("t_bad", "another quantity", 2.0, 1.0, 1e-6, "why"),
        B.row("t_zero", "zero reference", 1e-20, 0.0, 1e-12, "why", floor=1.0),
    ]
    assert [r["passed"] for r in rows] == [True, False, True]
    assert rows[1]["rel_error"] == pytest.approx(1.0, rel=1e-15)  # |2 - 1| / 1
    assert rows[2]["rel_error"] == pytest.approx(1e-20, rel=1e-12)  # relative to the floor
    text = format_table(rows)
    lines = text.splitlines()
    assert len(lines) == 2 + len(rows) + 1  # header, rule, rows, summary
    assert lines[0].split() == ["test", "quantity", "simulated", "reference", "rel.", "error", "tolerance", "result"]
    assert lines[3].rstrip().endswith("FAIL") and lines[2].rstrip().endswith("pass")
    col = lines[0].index("quantity")  # aligned columns
    assert all(line[col:].startswith(r["quantity"]) for line, r in zip(lines[2:-1], rows, strict=True))
    assert lines[-1] == "3 checks, 2 passed, 1 failed"
