"""``precomp validate-models``: the per-sample errors behind its tables, and the figure drawn from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from precomp.ident.io import default_models_dir
from precomp.ident.validate import validate_models


@pytest.fixture(scope="module")
def report() -> dict:
    """The shipped models' report with the part baselines' errors sample by sample."""
    return validate_models(default_models_dir(), progress=False, series=True)


def test_the_series_are_the_errors_the_tables_summarise(report: dict) -> None:
    series = report["series"]
    assert set(series) == set(report["parts"])
    for part, by_key in series.items():
        assert set(by_key) == set(report["parts"][part])
        for key, cell in by_key.items():
            n = cell["t_s"].size
            assert cell["speed_m_s"].shape == (n,) and np.all(cell["speed_m_s"] >= 0) and cell["speed_m_s"].max() > 0
            for model in ("ann", "lti"):
                assert cell[model].shape == (n, 2)
                for i, axis in enumerate(("x", "y")):
                    table = report["parts"][part][key][model][axis]
                    assert np.std(cell[model][:, i]) * 1e6 == pytest.approx(table["std_um"], rel=1e-9)
                    assert np.mean(cell[model][:, i]) * 1e6 == pytest.approx(table["mean_um"], rel=1e-9, abs=1e-9)


def test_the_figure_is_drawn_with_and_without_curves_or_baselines(report: dict, tmp_path: Path) -> None:
    from precomp.plots import plot_model_errors

    series = report["series"]
    curves = {"x": [[[0, 5.0, 6.0], [1, 4.0, 5.5]]], "y": [[]]}  # y: a network without a recorded curve
    tables = {k: v for k, v in report.items() if k != "series"}
    external = {k: v for k, v in tables.items() if k not in ("parts", "geometries_by_amax")}  # learn's, on one
    for name, shown, kept, drawn in (("full.png", tables, series, curves), ("external.svg", external, {}, {})):
        plot_model_errors(shown, kept, drawn, tmp_path / name, title="test")
    assert (tmp_path / "full.png").read_bytes()[:4] == b"\x89PNG"
    assert b"<svg" in (tmp_path / "external.svg").read_bytes()[:2000]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["external.svg", "full.png"]  # no temporary left behind


def test_test_parts_that_do_not_fit_a_small_workspace_are_skipped_with_why() -> None:
    """A 60 x 50 mm stage cannot trace the 150 mm airfoil: its models are measured on the letters, and the report
    says why the airfoil is missing instead of failing after the whole of `learn`."""
    from types import SimpleNamespace

    from precomp.ident.validate import validation_parts
    from precomp.trajectory import Limits

    small = SimpleNamespace(limits=Limits.from_values([[0.0, 0.06], [0.0, 0.05]], 0.3, 8.0))
    fits, skipped = validation_parts(small)
    assert set(skipped) == {"airfoil"} and "larger than the workspace" in skipped["airfoil"]
    assert {"letter_r", "letter_u"} <= set(fits)
    assert all(np.all(p.outer.points >= 0.0) and np.all(p.outer.points[:, 0] <= 0.06) for p in fits.values())
    fits, skipped = validation_parts(SimpleNamespace(limits=Limits.from_values([[-0.2, 0.2], [-0.2, 0.2]], 1.0, 40.0)))
    assert skipped == {} and "airfoil" in fits
