"""CI regression: every case in tests/regression/*.json re-measured with its fixed seed, within 10 % of the file.

Today's case ``baseline_short`` guards the simulated stage and the contour metrics (the letter-r baseline); the
optimizer's case joins once the shipped models exist. After an intended change of the numbers, refresh the files
with ``python scripts/refresh_regression.py`` (it prints the diff) and commit them with the change.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from precomp.regression import REGRESSION_DIR, compare, describe, load_expectations, measure_case

CASE_FILES = sorted(Path(REGRESSION_DIR).glob("*.json"))


def test_the_baseline_case_is_stored():
    assert "baseline_short" in [p.stem for p in CASE_FILES]


@pytest.mark.parametrize("path", CASE_FILES, ids=[p.stem for p in CASE_FILES])
def test_regression_case(path):
    case = load_expectations(path)
    measured = measure_case(case)
    failures = compare(measured["metrics"], case)
    hint = f"(if intended: python scripts/refresh_regression.py {path.stem})"
    stored, now = case.get("info", {}).get("preset_hash"), measured["info"].get("preset_hash")
    if stored and now and now != stored:
        hint += f"; the machine preset changed since the file was stored ({stored} -> {now})"
    assert not failures, "\n".join([*describe(measured["metrics"], case), hint])
