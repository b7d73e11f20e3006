"""The model diagnostics scripts: scripts/model_error.py and scripts/probe_starts.py with the shipped models."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")


def test_model_error_lists_the_worst_samples_of_a_run(tmp_path: Path, repo_root: Path, load_script, stage) -> None:
    """The listed deviations are the run's largest, the first one its L∞; the ANN errors are those of the run."""
    from precomp.evaluate import baseline_for_part, evaluate_run
    from precomp.trajectory import save

    ref = baseline_for_part(repo_root / "geometries" / "letter_c.svg", 1.5)
    path = tmp_path / "c.npz"
    save(ref, path)
    out = load_script("model_error").model_error(str(path), "letter_c.svg", None, seed=3, top=5)
    dev = [w["deviation_um"] for w in out["worst"]]
    assert len(dev) == 5 and dev == sorted(dev, reverse=True)
    linf = evaluate_run(stage.run(ref, seed=3).output, repo_root / "geometries" / "letter_c.svg").metrics.linf_m * 1e6
    assert dev[0] == pytest.approx(linf, abs=1e-3)
    # the shipped ANNs predict a baseline to a few µm (models/README.md), far below its tracking error
    assert 0.5 < out["model_error_std_um"]["x"] < 10 and 0.5 < out["model_error_std_um"]["y"] < 10
    assert all(
        abs(e) <= out["model_error_max_um"][a] + 1e-3 for w in out["worst"] for a, e in w["model_error_um"].items()
    )


def test_probe_references_have_their_event_where_they_say(load_script) -> None:
    probe = load_script("probe_starts")
    x, t_event = probe.start_reference(1.0, 2.0)
    k = int(round(t_event * probe.RATE_HZ))
    assert np.ptp(x[:k]) == 0 and x[k + 2] < x[k]  # at rest until the start, then moving (towards -x)
    x, t_event = probe.reversal_reference(0.2, 0.02)
    v = np.diff(x) * probe.RATE_HZ
    k = int(round(t_event * probe.RATE_HZ))
    assert abs(v[k]) < 0.2 * 0.02 and v[k - 20] > 0 > v[k + 20]  # zero speed at the event, reversing
    assert abs(v[-1]) < 1e-12 and np.max(np.abs(v)) == pytest.approx(0.02, rel=0.02)


def test_first_try_runs_one_optimized_job_with_every_seed(load_script) -> None:
    """scripts/first_try.py: each seed's measured L∞ is what a fresh ``optimize --run --seed`` measures (the job is
    optimized once, its runs differ only by the seed), the worst seed and the tolerance flag follow from them."""
    from precomp.geometry import bundled_geometry, load_part
    from precomp.ident.bundle import ModelBundle
    from precomp.workflows.job import optimize_job

    script = load_script("first_try")
    assert script.seeds_from("0-2") == [0, 1, 2] and script.seeds_from("4,7") == [4, 7]
    with pytest.raises(SystemExit, match="no bundled part 'nope'"):
        script.parts_from("nope")
    row = script.measure(str(bundled_geometry("letter_c")), 6.0, [0, 1], None)
    machine, models = ModelBundle.load_with_machine(None)
    part = load_part(bundled_geometry("letter_c"), limits=machine.limits)
    fresh = optimize_job(part, machine, a_max=6.0, models=models, run=True, seed=1)
    assert row["measured_linf_um_seeds"][1] == pytest.approx(fresh.measured.linf_m * 1e6, abs=0.01)
    assert row["measured_linf_um_seeds"][0] != row["measured_linf_um_seeds"][1]  # the seeds do differ
    assert row["measured_linf_um_worst"] == max(row["measured_linf_um_seeds"])
    assert row["held_every_seed"] == (row["measured_linf_um_worst"] <= row["tol_um"])


def test_error_split_friction_scale_spans_and_records(load_script) -> None:
    """scripts/error_split.py: the friction scale is (F_static + F_drag) / (m (2π f_c)²) per axis, a limiter span
    is widened by LIMITER_AFTER_S after it, and a record's one-run figure is validate-models' own."""
    from precomp.ident.io import default_models_dir
    from precomp.ident.validate import validate_models
    from precomp.machine.presets import load_preset
    from precomp.machine.simulated_stage import preset_without

    split = load_script("error_split")
    preset = load_preset("xy_linear_motor")
    fr, cable, fc, m = (
        preset["friction"],
        preset["cable"],
        preset["controller"]["crossover_hz"],
        preset["plant"]["mass_kg"],
    )
    x = (fr["coulomb_n"][0] * fr["static_ratio"] + cable["drag_n"][0]) / (m[0] * (2 * np.pi * fc[0]) ** 2) * 1e6
    assert split.friction_scale_um(preset)[0] == pytest.approx(x, rel=1e-12) and 5 < x < 20
    no_friction = split.friction_scale_um(preset_without(preset, "friction", "cable"))
    assert no_friction == [0.0, 0.0] and split.friction_scale_um({"plant": {}}) is None
    limited = np.zeros(100, dtype=bool)
    limited[10:12] = True
    after = int(round(split.LIMITER_AFTER_S * 400.0))
    assert np.flatnonzero(split._spans(limited, 400.0)).tolist() == list(range(10, 12 + after))
    records = split.split(str(default_models_dir()), repeats=2)
    one = validate_models(default_models_dir(), progress=False)["geometries"]["ann"]
    first = records[0]
    assert (
        first["a_max_m_s2"] == 1.0
        and first["ann_std_one_run_um"] == f"{one['x']['std_um']:.2f} / {one['y']['std_um']:.2f}"
    )
    assert 0 < first["limiter_share_pct"] < 100 and first["friction_scale_um"] == "12.1 / 12.3"
