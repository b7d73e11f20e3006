"""Per-axis ANN models (precomp.ident.ann): structure, training, determinism, files, Jacobian."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.ident import ann
from precomp.logs import Run
from precomp.machine.presets import load_preset
from precomp.trajectory import Trajectory

torch = pytest.importorskip("torch")

RATE = 400.0
NET = {"hidden": (24, 16, 8), "history": 40, "batch_size": 256, "threads": 1}
SMALL = {**NET, "progress": False}
DIRECTION = [1e-3, 1e-2]  # smoothing velocities of the direction features where a test uses them, m/s


# --------------------------------------------------------------------------- a small nonlinear stand-in machine


def _reference(n: int, seed: int, amp: float = 0.05) -> np.ndarray:
    """Smooth random reference (m) starting at rest: low-pass filtered noise."""
    rng = np.random.default_rng(seed)
    f = np.fft.rfftfreq(n, 1 / RATE)
    spec = (rng.normal(size=f.size) + 1j * rng.normal(size=f.size)) * np.exp(-((f / 2.0) ** 2))
    spec[0] = 0
    r = np.fft.irfft(spec, n)
    r = amp * r / np.max(np.abs(r)) + rng.uniform(-0.05, 0.05)
    ramp = np.minimum(1.0, np.arange(n) / (0.2 * RATE))
    return r * ramp + (1 - ramp) * r[0]


def _simulate(r: np.ndarray, sub: int = 4) -> np.ndarray:
    """A PD-controlled mass with Coulomb friction and cogging, following r (linearly interpolated)."""
    m, kp, kd, fc, cog = 4.0, 4e5, 2.5e3, 8.0, 3.0
    dt = 1 / (RATE * sub)
    x, v, r_prev = r[0], 0.0, r[0]
    out = np.empty_like(r)
    for i in range(len(r)):
        vr = (r[i] - r_prev) * RATE
        for s in range(sub):
            rr = r_prev + (r[i] - r_prev) * (s + 1) / sub
            f = kp * (rr - x) + kd * (vr - v) - fc * np.tanh(v / 1e-3) - cog * np.sin(2 * np.pi * x / 0.004)
            v += f / m * dt
            x += v * dt
        out[i] = x
        r_prev = r[i]
    return out


def _run(n: int, seed: int, rate_factor: int = 1, meta: dict | None = None) -> Run:
    """A two-axis run; x follows the stand-in machine, y is x's twin with another seed."""
    r = np.stack([_reference(n, seed), _reference(n, seed + 1000)], axis=1)
    y = np.stack([_simulate(r[:, 0]), _simulate(r[:, 1])], axis=1)
    if rate_factor > 1:  # the same motion logged faster: hold each sample (subsampling must recover it)
        r, y = np.repeat(r, rate_factor, axis=0), np.repeat(y, rate_factor, axis=0)
    ref = Trajectory(r, RATE * rate_factor)
    return Run(ref, y, np.zeros(len(r), bool), meta=dict(meta or {}, name=f"synthetic{seed}"))


@pytest.fixture(scope="module")
def runs() -> list[Run]:
    # the runs carry a machine file as collected runs do: the default machine's, whose 4 mm cogging pitch is the
    # stand-in machine's (the periodic features take their periods from it)
    return [_run(1200, seed, meta={"preset": load_preset()}) for seed in range(8)]


@pytest.fixture(scope="module")
def trained(runs: list[Run]) -> ann.AxisModel:
    # with the (optional) friction-direction features, so that every test of the trained model covers them
    return ann.AxisModel(epochs=12, lr=3e-3, seed=1, patience=50, direction_velocity_m_s=DIRECTION, **SMALL).fit(
        runs, "x"
    )


def _linear_part(model: ann.AxisModel, reference: np.ndarray) -> np.ndarray:
    """The prediction (m) of a "linear" model's fixed linear part alone, from its NumPy weights."""
    wts = model.numpy_weights()
    w = ann.windows(reference, model.history, model.lag)
    y = (w - w[:, -1:]) @ wts["lin_w"] + wts["lin_b"] + w[:, -1]
    if wts["per_w"] is not None:
        y = y + wts["periodic"].numpy(w) @ wts["per_w"]
    return y + wts["direction"].numpy(w) @ wts["dir_w"] if wts["dir_w"] is not None else y


# --------------------------------------------------------------------------- structure


def test_paper_network_has_117322_weights():
    net = ann.AxisNet()
    assert ann.n_weights(net) == 117_322
    assert net(torch.zeros(3, 200)).shape == (3,)


def test_import_does_not_import_torch():
    code = "import sys, precomp.ident.ann; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_windows_follow_eq4_indexing():
    r = np.arange(10.0)
    w = ann.windows(r, history=4, lag=1)
    assert w.shape == (10, 4)
    # output i sees r_{i-4} .. r_{i-1}; before the start the first sample (rest)
    np.testing.assert_array_equal(w[0], [0, 0, 0, 0])
    np.testing.assert_array_equal(w[2], [0, 0, 0, 1])
    np.testing.assert_array_equal(w[9], [5, 6, 7, 8])
    np.testing.assert_array_equal(ann.windows(r, history=4, lag=0)[9], [6, 7, 8, 9])


def test_axis_series_subsamples_integer_multiples_only():
    slow, fast = _run(300, 3), _run(300, 3, rate_factor=2)
    for a, b in zip(ann.axis_series(slow, "y"), ann.axis_series(fast, "y"), strict=True):
        np.testing.assert_array_equal(a, b)
    odd = Run(Trajectory(np.zeros((50, 2)), 1000.0), np.zeros((50, 2)), np.zeros(50, bool))
    with pytest.raises(PrecompError, match="1000 Hz"):
        ann.axis_series(odd, "x")
    with pytest.raises(PrecompError, match="axis 'z'"):
        ann.axis_series(slow, "z")


# --------------------------------------------------------------------------- training


def test_split_is_by_whole_runs_and_seeded():
    tr, va = ann.split_runs(10, 0.2, seed=4)
    assert len(va) == 2 and len(tr) == 8
    assert sorted(np.concatenate([tr, va]).tolist()) == list(range(10))
    np.testing.assert_array_equal(va, ann.split_runs(10, 0.2, seed=4)[1])
    assert any(not np.array_equal(va, ann.split_runs(10, 0.2, seed=s)[1]) for s in range(5, 10))
    with pytest.raises(PrecompError, match="at least 2 runs"):
        ann.split_runs(1, 0.2, seed=0)


def test_training_holds_out_whole_runs(trained: ann.AxisModel, runs: list[Run]):
    val_names = set(trained.validation_["runs"])
    train_names = set(trained.meta["train_runs"])
    assert val_names and train_names and not val_names & train_names
    assert val_names | train_names == {r.meta["name"] for r in runs}
    n_val = sum(r.reference.n for r in runs if r.meta["name"] in val_names)
    assert trained.validation_["n_samples"] == n_val
    assert trained.meta["n_train_samples"] == sum(r.reference.n for r in runs) - n_val


def test_small_ann_learns_the_stand_in_machine(trained: ann.AxisModel, runs: list[Run]):
    val = [r for r in runs if r.meta["name"] in set(trained.validation_["runs"])]
    # the naive predictor gamma_i = r_{i-1} (the newest input): its error is what the model must beat
    naive = np.concatenate([r.measured[:, 0] - ann.windows(r.reference.r[:, 0], 40, 1)[:, -1] for r in val])
    err = np.concatenate([trained.predict(r.reference.r[:, 0]) - r.measured[:, 0] for r in val])
    rms_naive, rms = np.sqrt(np.mean(naive**2)), np.sqrt(np.mean(err**2))
    assert rms < 0.25 * rms_naive
    assert trained.validation_["rms_um"] == pytest.approx(rms * 1e6, rel=1e-9)
    # the fixed linear part (normalisation "linear") holds most of the stand-in's friction through its direction
    # features; the MLP trained on the rest does not lose it
    lin = [_linear_part(trained, r.reference.r[:, 0]) - r.measured[:, 0] for r in val]
    assert rms < 1.02 * np.sqrt(np.mean(np.concatenate(lin) ** 2))
    # without them the MLP learns the friction the linear part misses
    fir = ann.AxisModel(epochs=12, lr=3e-3, seed=1, patience=50, direction_velocity_m_s=[], **SMALL).fit(runs, "x")
    lin = [_linear_part(fir, r.reference.r[:, 0]) - r.measured[:, 0] for r in val]
    assert fir.validation_["rms_um"] < 0.8e6 * np.sqrt(np.mean(np.concatenate(lin) ** 2))
    first, last = fir.history_[0]["val_rms_um"], min(h["val_rms_um"] for h in fir.history_)
    assert last < 0.8 * first


def test_same_seed_gives_bit_identical_weights(runs: list[Run]):
    cfg = dict(epochs=2, seed=7, **SMALL)
    a = ann.AxisModel(**cfg).fit(runs[:4], "y").net_.state_dict()
    b = ann.AxisModel(**cfg).fit(runs[:4], "y").net_.state_dict()
    c = ann.AxisModel(**{**cfg, "seed": 8}).fit(runs[:4], "y").net_.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_axes_trained_in_parallel_processes_equal_sequential_ones(runs: list[Run]):
    cfg = dict(epochs=1, seed=3, **NET)
    seq = ann.train_models(runs[:4], progress=False, **cfg)
    par = ann.train_models(runs[:4], progress=False, workers=2, **cfg)
    assert set(seq) == set(par) == {"x", "y"}
    for axis in seq:
        a, b = seq[axis].net_.state_dict(), par[axis].net_.state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a)
        assert par[axis].validation_ == seq[axis].validation_ and par[axis].meta["axis"] == axis


def test_absolute_normalisation_also_trains(runs: list[Run]):
    m = ann.AxisModel(epochs=2, seed=0, normalisation="absolute", **SMALL).fit(runs[:4], "x")
    assert m.net_.relative is False
    assert np.isfinite(m.validation_["std_um"])
    with pytest.raises(PrecompError, match="normalisation"):
        ann.AxisModel(normalisation="log")


def test_the_periodic_features_take_the_periods_of_the_runs_machine(runs: list[Run]):
    default = ann.AxisModel(epochs=1, seed=0, normalisation="linear", **SMALL).fit(runs[:3], "y")
    assert (default.periodic.position_m, default.periodic.force_m) == ((0.004, 0.002), (0.024,))
    assert default.meta["periodic_from"] == "machine xy_linear_motor"
    gantry = [
        Run(r.reference, r.measured, r.limiter, {**r.meta, "preset": load_preset("xy_heavy_gantry")}) for r in runs
    ]
    other = ann.AxisModel(epochs=1, seed=0, normalisation="linear", **SMALL).fit(gantry[:3], "x")
    assert (other.periodic.position_m, other.periodic.force_m) == ((0.005, 0.0025), (0.03,))
    bare = [Run(r.reference, r.measured, r.limiter, {"name": r.meta["name"]}) for r in runs]
    found = ann.AxisModel(epochs=1, seed=0, normalisation="linear", **SMALL).fit(bare, "x")
    assert found.meta["periodic_from"].startswith("estimated from the data")  # no machine file: the periodogram
    assert found.periodic.position_m == pytest.approx((0.004, 0.002), rel=0.01)  # the stand-in's 4 mm cogging
    given = ann.AxisModel(epochs=1, seed=0, normalisation="linear", periodic_position_m=[0.01], **SMALL)
    assert given.fit(gantry[:3], "x").periodic.position_m == (0.01,)  # periods given are kept


def test_linear_normalisation_holds_the_least_squares_fit(runs: list[Run]):
    m = ann.AxisModel(epochs=1, seed=0, normalisation="linear", direction_velocity_m_s=DIRECTION, **SMALL)
    m.fit(runs[:4], "x")
    assert m.net_.periodic == m.periodic and m.periodic.position_m  # periods from the runs' machine file
    train = [r for r in runs[:4] if r.meta["name"] in set(m.meta["train_runs"])]
    w = np.concatenate([ann.windows(r.reference.r[:, 0], 40, 1) for r in train])
    y = np.concatenate([r.measured[:, 0] for r in train]) - w[:, -1]
    assert m.net_.direction == m.direction and m.direction.velocity_m_s  # the friction-direction features
    x = np.column_stack([w - w[:, -1:], np.ones(len(w)), m.periodic.numpy(w), m.direction.numpy(w)])
    coef = np.linalg.lstsq(x, y, rcond=None)[0]
    lin = np.concatenate([_linear_part(m, r.reference.r[:, 0]) for r in train]) - w[:, -1]
    # the windows of smooth references are nearly collinear, so compare fits, not coefficients
    rms_lin, rms_lstsq = np.sqrt(np.mean((lin - y) ** 2)), np.sqrt(np.mean((x @ coef - y) ** 2))
    assert rms_lstsq * (1 - 1e-9) <= rms_lin <= 1.01 * rms_lstsq
    assert rms_lin < 0.3 * np.sqrt(np.mean(y**2))  # the linear part alone beats the naive predictor by far
    rel = ann.AxisModel(epochs=1, seed=0, normalisation="relative", **SMALL).fit(runs[:4], "x")
    assert not hasattr(rel.net_, "lin_w") and "lin_w" not in rel.net_.state_dict() and rel.net_.periodic is None
    assert rel.net_.direction is None and "dir_w" not in rel.net_.state_dict()


def test_periodic_features_learn_a_position_periodic_error_a_relative_fir_cannot():
    """An error that repeats every 4 mm along the track: the linear part with periodic features predicts it."""
    series = []
    for seed in range(6):
        r = _reference(1200, seed)
        newest = np.concatenate([[r[0]], r[:-1]])  # lag 1: the newest window sample is r_{i-1}
        series.append((r, newest + 5e-6 * np.sin(2 * np.pi * newest / 0.004 + 0.3)))
    errs = {}
    for name, periods in (("with", [0.004]), ("without", [])):
        m = ann.AxisModel(epochs=1, seed=0, normalisation="linear", periodic_position_m=periods, **SMALL)
        m.fit_series(series[:5])
        errs[name] = np.sqrt(np.mean((_linear_part(m, series[5][0]) - series[5][1]) ** 2))
    assert errs["without"] > 2e-6 and errs["with"] < 0.02 * errs["without"]
    feats = ann.PeriodicFeatures((0.004, 0.002), (0.024,), taps=5, stride=3)
    np.testing.assert_array_equal(feats.indices(40), [27, 30, 33, 36, 39])
    assert feats.indices(8).tolist() == [4, 7] and feats.count(40) == 2 * 3 * 5
    with pytest.raises(PrecompError, match="positive lengths"):
        ann.PeriodicFeatures((0.0,))


def test_direction_features_learn_a_friction_error_a_linear_fir_cannot():
    """A Coulomb-like error that flips with the direction of motion: the linear part with direction features
    predicts it, the FIR alone cannot (it is odd in the velocity, not linear in it)."""
    series = []
    for seed in range(6):
        r = _reference(1200, seed)
        newest = np.concatenate([[r[0]], r[:-1]])
        v = np.gradient(newest) * 400.0
        series.append((r, newest - 3e-6 * np.tanh(v / 2e-3)))
    errs = {}
    for name, velocities in (("with", DIRECTION), ("without", [])):
        m = ann.AxisModel(
            epochs=1, seed=0, normalisation="linear", periodic_position_m=[], direction_velocity_m_s=velocities, **SMALL
        )
        m.fit_series(series[:5])
        errs[name] = np.sqrt(np.mean((_linear_part(m, series[5][0]) - series[5][1]) ** 2))
    assert errs["without"] > 1e-6 and errs["with"] < 0.25 * errs["without"]
    feats = ann.DirectionFeatures(tuple(DIRECTION), taps=5, stride=3)
    assert feats.indices(40).tolist() == [27, 30, 33, 36, 39] and feats.count(40) == 2 * 5
    w = np.tile(np.arange(40.0) * 1e-3 / 400.0, (2, 1))  # 1 mm/s forward, then backward
    w[1] *= -1
    f = feats.numpy(w)
    np.testing.assert_allclose(f[0], -f[1])
    np.testing.assert_allclose(f[0, :5], np.tanh(1.0))  # v0 = 1 mm/s at 1 mm/s
    with pytest.raises(PrecompError, match="positive"):
        ann.DirectionFeatures((-1e-3,))


def test_linear_validation_measures_what_the_direction_features_carry(runs: list[Run]):
    """The stand-in machine has Coulomb friction: the linear part with direction features errs less on the
    held-out runs than the FIR alone."""
    with_ = ann.AxisModel(direction_velocity_m_s=DIRECTION, **SMALL).linear_validation(runs, "x")
    without = ann.AxisModel(**SMALL).linear_validation(runs, "x")  # ann.toml's default: none
    assert with_["std_um"] < 0.7 * without["std_um"] and with_["max_um"] >= with_["rms_um"] >= with_["std_um"]
    with pytest.raises(PrecompError, match="no linear part"):
        ann.AxisModel(normalisation="relative", **SMALL).linear_validation(runs, "x")


# --------------------------------------------------------------------------- files


def test_save_load_gives_bit_identical_predictions(trained: ann.AxisModel, runs: list[Run], tmp_path):
    path = tmp_path / "ann_x.pt"
    trained.save(path)
    back = ann.AxisModel.load(path)
    r = runs[0].reference.r[:, 0]
    np.testing.assert_array_equal(back.predict(r), trained.predict(r))
    assert back.config() == trained.config()
    assert back.validation_ == trained.validation_
    assert [p.name for p in tmp_path.iterdir()] == ["ann_x.pt"]  # no temporary left behind


def test_numpy_weights_reproduce_the_torch_model(trained: ann.AxisModel, runs: list[Run]):
    w = trained.windows(_reference(300, 5))
    got = ann.numpy_forward(trained.numpy_weights(), w)
    np.testing.assert_allclose(got, trained.predict_windows(w), rtol=0, atol=1e-12)
    assert trained.numpy_weights()["per_w"] is not None  # the periodic features, in torch and in NumPy
    assert trained.numpy_weights()["dir_w"] is not None  # and the direction features
    for norm in ("relative", "absolute", "linear_position", "increments"):
        m = ann.AxisModel(epochs=1, seed=0, normalisation=norm, **SMALL).fit(runs[:3], "x")
        np.testing.assert_allclose(ann.numpy_forward(m.numpy_weights(), w), m.predict_windows(w), rtol=0, atol=1e-12)


def test_linear_position_sees_where_the_window_is(runs: list[Run]):
    """ "linear_position": the newest input is the absolute position, so a shifted window predicts differently.

    "linear" is shift invariant, with periodic features only for shifts by a common multiple of their periods.
    """
    w = ann.windows(_reference(300, 5), 40, 1)[100:110]
    cases = (
        ("linear", [], 0.01, True),
        ("linear", [0.004, 0.002], 0.024, True),  # 24 mm: 6 and 12 periods of cogging, 1 of the ripple
        ("linear", [0.004, 0.002], 0.01, False),
        ("linear_position", [], 0.024, False),
        ("increments", [], 0.01, True),
    )
    for norm, periods, shift, invariant in cases:
        opts = {**SMALL, "periodic_position_m": periods, "periodic_force_m": [0.024] if periods else []}
        m = ann.AxisModel(epochs=1, seed=0, normalisation=norm, **opts).fit(runs[:3], "x")
        moved = m.predict_windows(w + shift) - shift
        assert np.allclose(moved, m.predict_windows(w), rtol=0, atol=1e-12) == invariant, (norm, periods, shift)
        if norm == "linear_position":
            assert m.net_.position and float(m.net_.in_scale[-1]) > 1e-3  # standardised by the spread of positions


def test_increments_feed_the_mlp_the_sample_to_sample_steps(runs: list[Run]):
    """ "increments": the MLP's inputs are the window's differences (standardised), its last input a constant 0."""
    import torch

    m = ann.AxisModel(epochs=1, seed=0, normalisation="increments", **SMALL).fit(runs[:3], "x")
    w = ann.windows(_reference(300, 5), m.history, 1)[100:110]
    net = m._inference_net()
    x = net.normalise_inputs(torch.from_numpy(w.copy())).numpy()
    np.testing.assert_allclose(x[:, :-1] * net.in_scale.numpy()[:-1] + net.in_offset.numpy()[:-1], np.diff(w, axis=1))
    assert np.all(x[:, -1] == 0.0) and m.net_.linear


def test_files_without_periodic_features_load_as_they_were(runs: list[Run]):
    """A model file written before the periodic features existed has none, whatever ann.toml now says."""
    m = ann.AxisModel(epochs=1, seed=0, periodic_position_m=[], periodic_force_m=[], **SMALL).fit(runs[:3], "x")
    state = m.state()
    for key in ("periodic_position_m", "periodic_force_m", "periodic_taps", "periodic_stride"):
        del state["config"][key]
    del state["meta"]["checksum"]  # files of that time had no checksum either
    back = ann.AxisModel.from_state(state)
    assert back.net_.periodic is None and not back.periodic.position_m
    r = runs[0].reference.r[:, 0]
    np.testing.assert_array_equal(back.predict(r), m.predict(r))


def test_load_refuses_foreign_files(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(PrecompError, match="not a precomp ANN model"):
        ann.AxisModel.load(bad)
    with pytest.raises(PrecompError, match="no such model file"):
        ann.AxisModel.load(tmp_path / "missing.pt")


# --------------------------------------------------------------------------- Jacobian


def test_jacobian_matches_autograd_and_finite_differences(trained: ann.AxisModel):
    r = _reference(120, 42, amp=0.01)
    out, band = trained.jacobian_windows(trained.windows(r))
    np.testing.assert_allclose(out, trained.predict(r), rtol=0, atol=1e-15)
    dense = trained.jacobian(r)
    assert dense.shape == (120, 120)
    np.testing.assert_array_equal(ann.band_to_dense(trained.jacobian(r, dense=False), trained.lag), dense)

    net = trained._inference_net()
    h, lag = trained.history, trained.lag

    def full(x: torch.Tensor) -> torch.Tensor:  # the whole-sequence map, padding included, built independently
        xp = torch.cat([x[:1].expand(h - 1 + lag), x])
        return net(xp.unfold(0, h, 1)[: len(x)])

    ref = torch.autograd.functional.jacobian(full, torch.tensor(r)).numpy()
    np.testing.assert_allclose(dense, ref, rtol=1e-12, atol=1e-12)
    # causal: gamma_i depends on r_j only for j <= i - lag (gamma_0 sees the rest at r_0 before the start)
    assert lag == 1 and np.all(np.triu(dense[1:, 1:]) == 0) and np.any(np.tril(dense, k=-1) != 0)

    eps = 1e-9  # piecewise linear network: tiny steps stay on one linear piece
    for j in (0, 3, 60, 118):
        rp, rm = r.copy(), r.copy()
        rp[j] += eps
        rm[j] -= eps
        fd = (trained.predict(rp) - trained.predict(rm)) / (2 * eps)
        np.testing.assert_allclose(fd, dense[:, j], atol=1e-5)


# --------------------------------------------------------------------------- machines and the CLI


def _machine_meta(preset: dict) -> dict:
    from precomp.ident.io import machine_info

    return machine_info(preset)


def test_model_for_another_preset_is_refused(tmp_path):
    preset = load_preset()
    other = {**preset, "limits": {**preset["limits"], "velocity_m_s": 1.0}}
    runs = [_run(400, seed, meta=_machine_meta(preset)) for seed in range(3)]
    models = ann.train_models(runs, ["x"], progress=False, epochs=1, seed=0, **NET)
    ann.save_models(models, tmp_path, [])
    path = tmp_path / "ann_x.pt"
    assert ann.AxisModel.load(path, machine=preset).meta["preset_hash"] == _machine_meta(preset)["preset_hash"]
    with pytest.raises(PrecompError, match="models made for machine xy_linear_motor"):
        ann.AxisModel.load(path, machine=other)


def test_runs_from_two_presets_are_refused():
    runs = [
        _run(300, 0, meta={"machine": "a", "preset_hash": "1"}),
        _run(300, 1, meta={"machine": "b", "preset_hash": "2"}),
    ]
    with pytest.raises(PrecompError, match="different machines"):
        ann.train_models(runs, ["x"], progress=False, epochs=1, **NET)


def _logged_runs(folder) -> tuple[Path, dict]:
    """Three short runs of the stand-in machine logged as MCAP files in ``folder``, and their machine metadata."""
    from precomp.logs import write_run

    meta = _machine_meta(load_preset())
    for seed in range(3):
        write_run(_run(500, seed, meta=meta), folder / f"run_{seed}.mcap")
    return folder, meta


def test_cli_train_writes_models_and_metadata(tmp_path, capsys):
    from precomp.cli import main
    from precomp.ident.io import read_metadata

    data, meta = _logged_runs(tmp_path / "data")
    out = tmp_path / "models"
    assert main(["train", str(data), "-o", str(out), "--epochs", "1", "--threads", "1", "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["ann_x.pt", "ann_y.pt", "metadata.json"]
    md = read_metadata(out / "metadata.json")
    assert md["preset_hash"] == meta["preset_hash"] and md["history"] == 200 and md["rate_hz"] == 400.0
    assert md["normalisation"] == ann.load_defaults().model.normalisation and len(md["dataset_hash"]) == 64
    assert set(md["axes"]) == {"x", "y"} and md["axes"]["y"]["validation"]["std_um"] > 0
    text = capsys.readouterr().out
    assert "x: ann_x.pt" in text and "validation error" in text
    model = ann.AxisModel.load(out / "ann_y.pt", machine=load_preset())
    assert model.meta["dataset_hash"] == md["dataset_hash"]


def test_cli_train_members_writes_an_ensemble_the_bundle_loads(tmp_path, capsys):
    from precomp.cli import main
    from precomp.ident.bundle import ModelBundle
    from precomp.ident.ensemble import EnsembleAxisModel
    from precomp.ident.io import read_metadata
    from precomp.machine import load_machine

    data, _ = _logged_runs(tmp_path / "data")
    out = tmp_path / "models"
    args = ["train", str(data), "-o", str(out), "--epochs", "1", "--threads", "1", "--no-progress", "--members", "2"]
    assert main([*args, "--seed", "3"]) == 0
    files = ["ann_x.pt", "ann_x_1.pt", "ann_y.pt", "ann_y_1.pt", "metadata.json"]
    assert sorted(p.name for p in out.iterdir()) == files
    member = read_metadata(out / "metadata.json")["axes"]["x"]["members"][0]
    assert member["file"] == "ann_x_1.pt" and member["seed"] == 4 and member["validation"]["std_um"] > 0
    assert "member ann_x_1.pt (seed 4)" in capsys.readouterr().out
    bundle = ModelBundle.load(out, load_machine("xy_linear_motor"), require_lti=False)
    ens = bundle.ann["x"]
    assert isinstance(ens, EnsembleAxisModel) and [m.seed for m in ens.members] == [3, 4]
    r = _reference(300, 5)
    assert np.max(np.abs(ens.members[0].predict(r) - ens.members[1].predict(r))) > 0
    assert main([*args[:-1], "0"]) == 2  # --members 0: one line, exit 2


def test_validate_models_reports_table_2a(tmp_path):
    from precomp.ident.validate import validate_models
    from precomp.machine import load_machine

    machine = load_machine("xy_linear_motor")
    meta = _machine_meta(machine.preset)
    runs = [_run(400, seed, meta=meta) for seed in range(3)]
    ann.save_models(ann.train_models(runs, progress=False, epochs=1, seed=0, **NET), tmp_path, [])
    report = validate_models(tmp_path, progress=False)
    assert report["validation"]["lti"] is None  # no lti.json in the folder, no data given
    assert set(report["parts"]) == {"letter_u", "letter_r", "letter_c", "letter_h", "airfoil"}
    assert set(report["geometries_by_amax"]) == {"1", "3"}
    for axis in ("x", "y"):
        cell = report["geometries"]["ann"][axis]
        assert np.isfinite(cell["mean_um"]) and cell["std_um"] > 0
    assert report["geometries"] == report["geometries_by_amax"]["1"]


def test_the_shipped_models_carry_their_own_error_report():
    from precomp.ident.io import default_models_dir
    from precomp.ident.validate import baseline_errors_um, saved_report

    report = saved_report(default_models_dir())
    assert report is not None, "models/validation.json is missing or stale: precomp validate-models --save"
    a, stds = baseline_errors_um(report, 1.0)
    assert a == 1.0 and set(stds) == {"x", "y"} and all(0 < v < 20 for v in stds.values())


def test_a_saved_report_is_read_for_its_own_models_only(tmp_path):
    from precomp.ident.validate import REPORT_FILE, baseline_errors_um, save_report, saved_report

    machine_meta = _machine_meta(load_preset("xy_linear_motor"))
    runs = [_run(400, seed, meta=machine_meta) for seed in range(3)]
    ann.save_models(ann.train_models(runs, progress=False, epochs=1, seed=0, **NET), tmp_path, [])
    cell = {"ann": {"x": {"mean_um": 0.1, "std_um": 3.5}, "y": {"mean_um": 0.0, "std_um": 4.5}}}
    report = {"geometries_by_amax": {"1": cell, "3": {"ann": {"x": {"std_um": 7.0}, "y": {"std_um": 9.0}}}}}
    assert saved_report(tmp_path) is None  # none written yet
    save_report(tmp_path, report)
    assert saved_report(tmp_path) == report
    assert baseline_errors_um(report, 1.2) == (1.0, {"x": 3.5, "y": 4.5})
    assert baseline_errors_um(report, 2.0) == (3.0, {"x": 7.0, "y": 9.0})  # nearest by ratio: 3/2 < 2/1
    assert baseline_errors_um({"validation": {}}, 1.0) is None
    # the models trained again (another metadata.json): the report is theirs no longer
    ann.save_models(ann.train_models(runs, progress=False, epochs=1, seed=1, **NET), tmp_path, [])
    assert (tmp_path / REPORT_FILE).is_file() and saved_report(tmp_path) is None
    (tmp_path / REPORT_FILE).write_text("{not json", encoding="utf-8")
    assert saved_report(tmp_path) is None


def test_training_series_are_the_limited_setpoints_where_the_limiter_acted():
    from precomp.machine import load_machine

    machine = load_machine("xy_linear_motor")
    n = 200
    r = np.zeros((n, 2))
    r[20:, 0] = 0.3 / RATE * np.arange(n - 20)  # a 0.3 m/s velocity step on x: 120 m/s² > the 40 m/s² limit
    run = machine.run(Trajectory(r, RATE), seed=1)
    assert run.limiter.any()
    limited = machine.limit(run.reference)[0]
    assert np.max(np.abs(limited[:, 0] - r[:, 0])) > 1e-5  # the limiter changed the setpoints
    ref, meas = ann.axis_series(run, "x")
    np.testing.assert_array_equal(ref, limited[:, 0])
    np.testing.assert_array_equal(meas, run.measured[:, 0])
    np.testing.assert_array_equal(ann.axis_series(run, "x", limited=False)[0], r[:, 0])
    calm = _run(300, 3)  # the limiter never acted: the reference itself
    np.testing.assert_array_equal(ann.axis_series(calm, "y")[0], calm.reference.r[:, 1])


def test_training_further_moves_the_mlp_only_and_learns_the_new_runs(trained: ann.AxisModel):
    """fit_further (the training generations): from the fitted weights, normalisation and linear part kept, it learns
    what the new runs add (here a direction-dependent 10 µm offset the model does not predict)."""
    model = ann.AxisModel.from_state(trained.state())

    def pair(seed: int) -> tuple[np.ndarray, np.ndarray]:
        r = _reference(1200, seed)
        return r, trained.predict(r) + 10e-6 * np.tanh(np.gradient(r) * RATE / 0.01)

    pairs = [pair(seed) for seed in range(40, 45)]
    record = model.fit_further(pairs[:4], pairs[4:], epochs=8, lr=3e-3, report={"new": pairs[4:]})
    assert record["epochs_run"] >= 1 and record["n_train_samples"] == 4 * 1200
    assert record["error_after"]["new"]["rms_um"] < 0.5 * record["error_before"]["new"]["rms_um"]
    before, after = trained.numpy_weights(), model.numpy_weights()
    for key in ("lin_w", "in_offset", "in_scale", "per_w", "dir_w"):
        np.testing.assert_array_equal(before[key], after[key])
    assert before["out_scale"] == after["out_scale"] and before["lin_b"] == after["lin_b"]
    assert not np.array_equal(before["layers"][0][0], after["layers"][0][0])
    with pytest.raises(PrecompError, match="not trained"):
        ann.AxisModel(**SMALL).fit_further(pairs[:1], pairs[1:2], epochs=1, lr=1e-3)
