"""Closed-loop LTI identification (precomp.ident.lti), model files and metadata (precomp.ident.io)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from scipy.signal import butter, lfilter

from precomp.errors import PrecompError
from precomp.ident import io as mio
from precomp.ident import lti

RATE = 400.0


def make_runs(
    model: lti.LTIModel, lengths: list[int], noise_m: float, seed: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Band-limited random references (8 Hz, ~16 mm std) around random offsets; white output noise."""
    rng = np.random.default_rng(seed)
    b, a = butter(2, 8.0 / (RATE / 2))
    runs = []
    for n in lengths:
        u = lfilter(b, a, rng.normal(size=(n, 2)), axis=0) * 0.05 + rng.uniform(-0.1, 0.1, size=2)
        runs.append((u, model.simulate(u, RATE) + rng.normal(size=(n, 2)) * noise_m))
    return runs


def discrete_poles(model: lti.LTIModel, rate_hz: float = RATE) -> np.ndarray:
    return np.sort_complex(np.linalg.eigvals(lti.c2d(model.A, model.B, 1 / rate_hz)[0]))


@pytest.fixture(scope="module")
def true_model() -> lti.LTIModel:
    return lti.example_system(RATE)


# --------------------------------------------------------------------------- recovery


def test_recovers_known_system_from_noisy_runs(true_model):
    # 100 um noise on ~16 mm signals (0.6 %): the eigenvalue error is ~2e-4 (seeds 1-3), a 5x margin
    # to 1e-3; with 10x the noise the same data set misses the 1e-3 bound, so the check has teeth.
    runs = make_runs(true_model, [9000, 6000, 5000], 1e-4, seed=1)
    model = lti.SubspaceIdentifier(order=4, horizon=20, refine=False).fit(runs, dt_s=1 / RATE)
    err = np.max(np.abs(discrete_poles(model) - discrete_poles(true_model)))
    assert err < 1e-3
    assert model.is_stable()
    np.testing.assert_allclose(model.dc_gain(), np.eye(2), atol=1e-3)
    sv = np.asarray(model.singular_values)
    assert sv[3] / sv[4] > 20  # the order is visible in the singular values
    # the free-run error is the noise level: the model is as good as the data allow
    for axis in ("x", "y"):
        assert 90 < model.report["fit"][axis]["rms_um"] < 110


def test_simulation_starts_at_rest(true_model):
    u = np.tile([0.05, -0.02], (50, 1))
    y = true_model.simulate(u, 1000.0)
    np.testing.assert_allclose(y, u, atol=1e-12)  # DC gain I, at rest from the start


def test_streamed_and_in_memory_agree(true_model):
    runs = make_runs(true_model, [1500, 2300, 900], 1e-5, seed=2)
    k = 8
    streamed = lti.SubspaceIdentifier(horizon=k, chunk_rows=97).r_factor(runs)
    # in memory: the whole block-Hankel matrix, row by row from its definition, one QR
    rows = []
    for u, y in runs:
        for j in range(u.shape[0] - 2 * k + 1):
            rows.append(
                np.concatenate(
                    [
                        u[j + k : j + 2 * k].ravel(),
                        u[j : j + k].ravel(),
                        y[j : j + k].ravel(),
                        y[j + k : j + 2 * k].ravel(),
                    ]
                )
            )
    H = np.array(rows)
    R = np.linalg.qr(H, mode="r")
    assert streamed.rows == H.shape[0]
    scale = np.max(np.abs(R.T @ R))
    np.testing.assert_allclose(streamed.R.T @ streamed.R, R.T @ R, rtol=0, atol=1e-12 * scale)
    a = lti.SubspaceIdentifier(horizon=k, chunk_rows=97).fit(runs, dt_s=1 / RATE)
    b = lti.SubspaceIdentifier(horizon=k, chunk_rows=10**9).fit(runs, dt_s=1 / RATE)
    np.testing.assert_allclose(np.sort_complex(a.poles()), np.sort_complex(b.poles()), rtol=1e-9)
    u = runs[0][0]
    np.testing.assert_allclose(a.simulate(u), b.simulate(u), rtol=0, atol=1e-12)


def test_many_runs_of_different_lengths(true_model):
    lengths = [41, 200, 350, 777, 1200, 2500, 3100, 60, 5000, 1800, 900, 2200]  # 41 and 60: too short for k=20
    runs = make_runs(true_model, lengths, 1e-5, seed=3)
    si = lti.SubspaceIdentifier(horizon=20)
    model = si.fit(runs, dt_s=1 / RATE)
    assert model.report["n_runs"] == len(lengths)
    assert model.report["hankel_columns"] == sum(max(0, n - 39) for n in lengths)
    assert np.max(np.abs(discrete_poles(model) - discrete_poles(true_model))) < 1e-3


def test_runs_as_run_objects(true_model):
    from precomp.logs import Run
    from precomp.trajectory import Trajectory

    runs = [
        Run(Trajectory(u, RATE), y, np.zeros(len(u), bool)) for u, y in make_runs(true_model, [3000, 2000], 1e-6, 4)
    ]
    model = lti.SubspaceIdentifier().fit(runs)
    assert model.dt_s == pytest.approx(1 / RATE)
    assert model.axes == ("x", "y")
    assert max(v["rms_um"] for v in model.report["fit"].values()) < 2.0


def test_refinement_does_not_hurt(true_model):
    runs = make_runs(true_model, [3000], 1e-5, seed=5)
    plain = lti.SubspaceIdentifier(order=4, refine=False).fit(runs, dt_s=1 / RATE)
    refined = lti.SubspaceIdentifier(order=4, refine=True, refine_max_time_s=10).fit(runs, dt_s=1 / RATE)
    assert refined.report["refine"]["cost_ratio"] <= 1.0
    for axis in ("x", "y"):
        assert refined.report["fit"][axis]["rms_um"] <= plain.report["fit"][axis]["rms_um"] * 1.001


def test_bad_data_is_refused(true_model):
    runs = make_runs(true_model, [2000], 1e-6, seed=6)
    u, y = runs[0]
    with pytest.raises(PrecompError, match="DC gain"):
        lti.SubspaceIdentifier(order=4).fit([(u, 3 * y)], dt_s=1 / RATE)
    with pytest.raises(PrecompError, match="too little data"):
        lti.SubspaceIdentifier(order=4, horizon=20).fit([(u[:60], y[:60])], dt_s=1 / RATE)
    with pytest.raises(PrecompError, match="at least 2 runs"):
        lti.SubspaceIdentifier().fit(runs, dt_s=1 / RATE)  # the order is chosen on held-out runs
    with pytest.raises(PrecompError, match="no candidate order"):
        lti.SubspaceIdentifier(horizon=4, order_candidates=(4, 6)).fit(runs, dt_s=1 / RATE)
    with pytest.raises(PrecompError, match="horizon"):
        lti.SubspaceIdentifier(order=4, horizon=4).fit(runs, dt_s=1 / RATE)
    with pytest.raises(PrecompError, match="dt_s"):
        lti.SubspaceIdentifier().fit(runs)


# --------------------------------------------------------------------------- conversions and files


def test_continuous_discrete_round_trip():
    rng = np.random.default_rng(7)
    M = rng.normal(size=(4, 4))
    A = M - (np.max(np.linalg.eigvals(M).real) + 5.0) * np.eye(4)  # stable, real parts <= -5 rad/s
    B = rng.normal(size=(4, 2))
    for dt in (1e-3, 2.5e-3):
        Ad, Bd = lti.c2d(A, B, dt)
        A2, B2 = lti.d2c(Ad, Bd, dt)
        np.testing.assert_allclose(A2, A, atol=1e-8 * np.max(np.abs(A)))
        np.testing.assert_allclose(B2, B, atol=1e-8 * np.max(np.abs(B)))
    with pytest.raises(PrecompError, match="negative real axis"):
        lti.d2c(np.diag([0.9, -0.5]), np.ones((2, 1)), 1e-3)


def test_simulate_matches_plain_recursion(true_model):
    rng = np.random.default_rng(8)
    u = rng.normal(size=(333, 2)) * 0.01
    Ad, Bd, C, D = true_model.discretize(1000.0)
    x = lti.steady_state(Ad, Bd, u[0])
    ref = []
    for uk in u:
        ref.append(C @ x + D @ uk)
        x = Ad @ x + Bd @ uk
    np.testing.assert_allclose(true_model.simulate(u, 1000.0), np.array(ref), atol=1e-14)


def test_save_load_round_trip(tmp_path, true_model):
    runs = make_runs(true_model, [3000], 1e-6, seed=9)
    model = lti.SubspaceIdentifier(order=4).fit(runs, dt_s=1 / RATE).with_meta(machine="m", preset_hash="abc")
    path = model.save(tmp_path / "models" / "lti.json")
    assert [p.name for p in path.parent.iterdir()] == ["lti.json"]  # no temporary file left
    back = lti.LTIModel.load(path)
    for k in "ABCD":
        np.testing.assert_array_equal(getattr(back, k), getattr(model, k))
    assert back.dt_s == model.dt_s and back.axes == model.axes and back.meta == model.meta
    assert back.singular_values == model.singular_values
    assert back.fit_report() == json.loads(json.dumps(model.fit_report()))
    np.testing.assert_array_equal(back.simulate(runs[0][0]), model.simulate(runs[0][0]))
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    with pytest.raises(PrecompError, match="not an LTI model"):
        lti.LTIModel.load(tmp_path / "bad.json")
    with pytest.raises(PrecompError, match="no such"):
        lti.LTIModel.load(tmp_path / "missing.json")


# --------------------------------------------------------------------------- metadata


def test_model_for_another_preset_is_refused(tmp_path, true_model):
    from precomp.machine.presets import load_preset

    preset = load_preset("xy_linear_motor")
    other = json.loads(json.dumps(preset))
    other["machine"]["name"] = "other_stage"
    other["limits"]["velocity_m_s"] = 0.5
    meta = mio.model_metadata(mio.machine_info(preset))
    mio.check_machine(meta, preset)  # the same machine passes
    mio.check_machine(meta, "xy_linear_motor")
    with pytest.raises(PrecompError, match=r"models made for machine xy_linear_motor \(hash .*\), not for other"):
        mio.check_machine(meta, other)
    with pytest.raises(PrecompError, match="unknown machine"):
        mio.check_machine({"machine": None, "preset_hash": None}, preset)
    path = true_model.with_meta(**meta).save(tmp_path / "lti.json")
    lti.LTIModel.load(path, machine=preset)
    with pytest.raises(PrecompError, match="other_stage"):
        lti.LTIModel.load(path, machine=other)


def test_metadata_files_and_dataset_hash(tmp_path):
    meta = {"machine": "m", "preset_hash": "0123", "x": [1, 2]}
    mio.write_metadata(tmp_path / "meta.json", meta)
    assert mio.read_metadata(tmp_path / "meta.json") == meta
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "r1.mcap").write_bytes(b"one")
    (tmp_path / "a" / "r2.mcap").write_bytes(b"two")
    (tmp_path / "b" / "r1.mcap").write_bytes(b"one")
    (tmp_path / "b" / "r2.mcap").write_bytes(b"two")
    h = mio.dataset_hash([tmp_path / "a" / "r2.mcap", tmp_path / "a" / "r1.mcap"])
    assert h == mio.dataset_hash([tmp_path / "b" / "r1.mcap", tmp_path / "b" / "r2.mcap"])  # folders, order
    (tmp_path / "b" / "r2.mcap").write_bytes(b"twO")
    assert h != mio.dataset_hash([tmp_path / "b" / "r1.mcap", tmp_path / "b" / "r2.mcap"])
    assert mio.expand_data_paths([tmp_path / "a"]) == [tmp_path / "a" / "r1.mcap", tmp_path / "a" / "r2.mcap"]
    with pytest.raises(PrecompError, match="no such"):
        mio.expand_data_paths([tmp_path / "nothing"])
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(PrecompError, match="JSON object"):
        mio.read_metadata(tmp_path / "bad.json")


# --------------------------------------------------------------------------- EMPS (real data)


def test_emps_free_run_error_within_15_um(tmp_path, capsys, emps_dir):
    """The Done-when: ``precomp import`` + ``precomp identify --order 4`` on DATA_EMPS, <= 15 um RMS free run."""
    mat = emps_dir / "DATA_EMPS.mat"
    if not mat.is_file():
        pytest.skip(f"EMPS data not found in {emps_dir}")
    import scipy.io

    from precomp.cli import main

    run_path, model_path = tmp_path / "emps.mcap", tmp_path / "lti.json"
    assert main(["import", str(mat), "-o", str(run_path)]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["identify", str(run_path), "-o", str(model_path), "--order", "4", "--no-progress", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model = lti.LTIModel.load(model_path)
    assert model.order == 4 and model.axes == ("x",)
    # independent check of the error on the original file, at its own rate, from rest at qg[0]
    data = scipy.io.loadmat(mat)
    qg, qm = data["qg"].ravel(), data["qm"].ravel()
    rate = 1.0 / float(np.median(np.diff(data["t"].ravel())))
    rms = float(np.sqrt(np.mean((model.simulate(qg, round(rate))[:, 0] - qm) ** 2)))
    tracking = float(np.sqrt(np.mean((qg - qm) ** 2)))
    assert tracking > 500e-6  # the loop's own error is large: the model explains it
    assert rms <= 15e-6
    assert report["fit"]["x"]["rms_um"] == pytest.approx(rms * 1e6, rel=1e-6)
    assert report["meta"]["dataset_hash"] == mio.dataset_hash([run_path])
    np.testing.assert_allclose(model.dc_gain(), [[1.0]], atol=1e-3)


# --------------------------------------------------------------------------- the order, chosen from the data


def eight_state_system() -> lti.LTIModel:
    """The example loops, each followed by its own 2nd-order sensor/filter lag (60 Hz / ζ 0.5 and 45 Hz / ζ 0.7):
    eight states, two axes of four, as a closed loop with a PID and a filtered measurement has."""
    base = lti.example_system(RATE)
    A = np.zeros((8, 8))
    B = np.zeros((8, 2))
    C = np.zeros((2, 8))
    A[:4, :4], B[:4] = base.A, base.B
    for k, (f_hz, zeta) in enumerate(((60.0, 0.5), (45.0, 0.7))):
        w, i = 2 * np.pi * f_hz, 4 + 2 * k
        A[i, i + 1] = 1.0
        A[i + 1, i : i + 2] = [-w * w, -2 * zeta * w]
        A[i + 1, :4] = w * w * base.C[k]  # the lag's input is the loop's output
        C[k, i] = 1.0
    return lti.LTIModel(A, B, C, np.zeros((2, 2)), 1 / RATE)


def broadband_runs(model: lti.LTIModel, lengths: list[int], noise_m: float, seed: int) -> list:
    """References low-passed at 50 Hz (~2 mm std), so that the lags show in the data."""
    rng = np.random.default_rng(seed)
    b, a = butter(2, 50.0 / (RATE / 2))
    runs = []
    for n in lengths:
        u = lfilter(b, a, rng.normal(size=(n, 2)), axis=0) * 0.002 + rng.uniform(-0.1, 0.1, size=2)
        u[:5] = u[5]  # at rest at the start, as identification runs are
        runs.append((u, model.simulate(u, RATE) + rng.normal(size=(n, 2)) * noise_m))
    return runs


#: candidates 4-10 on held-out runs, the refinement bounded (the test's runs need few evaluations)
CHOOSE = lti.SubspaceIdentifier(order_candidates=(4, 6, 8, 10), holdout_fraction=0.4, refine_max_nfev=20)


def test_the_order_is_chosen_on_held_out_runs(true_model):
    # the example loop has 4 states: the larger candidates fit the held-out runs no better, so 4 is kept
    runs = make_runs(true_model, [3000, 2500, 2000, 2200, 1800], 1e-5, seed=11)
    ident = lti.SubspaceIdentifier(order_candidates=(2, 4, 6), holdout_fraction=0.4, refine_max_nfev=20)
    model = ident.fit(runs, dt_s=1 / RATE)
    sel = model.report["order_selection"]
    assert model.order == sel["chosen"] == 4 and sel["candidates"] == [2, 4, 6] and sel["holdout_runs"] == 2
    err = {int(n): np.sqrt(np.mean(np.square(v))) for n, v in sel["holdout_rms_um"].items()}
    assert err[2] > 3 * err[4]  # too few states miss the dynamics on runs they never saw
    assert err[6] > err[4] / (1 + ident.select_rtol)  # and more states did not buy more than the tolerance
    # 6 bought nothing over 4, so 8 and 10 (the costliest fits) are not tried
    assert CHOOSE.fit(runs, dt_s=1 / RATE).report["order_selection"]["candidates"] == [4, 6]
    # an eight-state closed loop: 4 states err many times more on the held-out runs, and 8 is chosen
    eight = eight_state_system()
    runs = broadband_runs(eight, [3000, 2500, 2000, 2200, 1800], 1e-7, seed=12)
    model = CHOOSE.fit(runs, dt_s=1 / RATE)
    sel = model.report["order_selection"]
    err = {int(n): np.sqrt(np.mean(np.square(v))) for n, v in sel["holdout_rms_um"].items()}
    assert model.order == sel["chosen"] == 8, err
    assert err[4] > 5 * err[8]
    # the same data and seed choose the same way; an order given is used as it is
    again = CHOOSE.fit(runs, dt_s=1 / RATE)
    assert again.report["order_selection"] == sel
    np.testing.assert_array_equal(again.A, model.A)
    fixed = lti.SubspaceIdentifier(order=6, refine_max_nfev=20).fit(runs, dt_s=1 / RATE)
    assert fixed.order == 6 and "order_selection" not in fixed.report


# --------------------------------------------------------------------------- one model per axis


def separate_loops() -> lti.LTIModel:
    """The example's two loops (15 Hz / ζ 0.6, 25 Hz / ζ 0.4) without its cross terms: separate axes, DC gain I."""
    A, B = np.zeros((4, 4)), np.zeros((4, 2))
    for k, (f_hz, zeta) in enumerate(((15.0, 0.6), (25.0, 0.4))):
        w, i = 2 * np.pi * f_hz, 2 * k
        A[i, i + 1] = 1.0
        A[i + 1, i : i + 2] = [-w * w, -2 * zeta * w]
        B[i + 1, k] = w * w
    C = np.zeros((2, 4))
    C[0, 0] = C[1, 2] = 1.0
    return lti.LTIModel(A, B, C, np.zeros((2, 2)), 1 / RATE)


def test_per_axis_models_are_joined_without_coupling():
    true = separate_loops()
    runs = make_runs(true, [6000, 5000], 1e-5, seed=4)
    ident = lti.SubspaceIdentifier(order=2, per_axis=True, refine_max_nfev=20)
    model = ident.fit(runs, dt_s=1 / RATE)
    assert model.order == 4 and model.axes == ("x", "y")
    assert {a: r["order"] for a, r in model.report["per_axis"].items()} == {"x": 2, "y": 2}
    assert np.max(np.abs(discrete_poles(model) - discrete_poles(true))) < 1e-3
    # block-diagonal: no path from one axis's reference to the other's position, by construction
    for m in (model.A, model.B, model.C):
        assert not m[: m.shape[0] // 2, m.shape[1] // 2 :].any() and not m[m.shape[0] // 2 :, : m.shape[1] // 2].any()
    step = np.zeros((400, 2))
    step[50:, 0] = 1e-3
    out = model.simulate(step, RATE)
    assert not out[:, 1].any() and abs(out[-1, 0] - 1e-3) < 1e-5
    np.testing.assert_allclose(model.dc_gain(), np.eye(2), atol=1e-3)
    for axis in ("x", "y"):  # the joined model's free-run error on all the data: the noise level
        assert 9 < model.report["fit"][axis]["rms_um"] < 11
    # the CLI's report says each axis's order
    from precomp.cli.ident import format_report

    text = format_report(model.fit_report())
    assert "axis x on its own: order 2" in text and "per axis" in text
    # one reference per measured axis, or no per-axis model
    u, y = runs[0]
    with pytest.raises(PrecompError, match="one reference per measured axis"):
        ident.fit([(np.hstack([u, u[:, :1]]), y)], dt_s=1 / RATE)
