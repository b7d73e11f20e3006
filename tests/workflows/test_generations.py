"""Training generations (precomp.workflows.generations): optimised contours run on the machine, seeded and resumable."""

from __future__ import annotations

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.ident.io import default_models_dir
from precomp.logs import read_run
from precomp.machine import load_machine
from precomp.machine.presets import load_preset
from precomp.trajectory import check_limits
from precomp.workflows import generations
from precomp.workflows.generations import FurtherSettings, GenerationSettings, PerturbSettings


def test_generation_data_are_optimized_contours_run_on_the_machine(tmp_path):
    """--generations: parts optimised with the shipped models, run with a perturbed copy, logged; deterministic
    and resumable."""
    pytest.importorskip("casadi")
    machine = load_machine("xy_linear_motor")
    cfg = GenerationSettings.load().with_changes(
        contours=1,
        contour_radius_m=(0.004, 0.005),
        amax_m_s2=(2.0, 3.0),
        perturb=PerturbSettings(1, (2e-6, 3e-6), (0.01, 0.01)),
    )
    files = generations.optimize_and_collect(default_models_dir(), tmp_path, machine, 1, 5, False, cfg)
    assert [f.name for f in files] == ["gen1_00000.mcap", "gen1_00000_p0.mcap"]
    run, copy = read_run(files[0]), read_run(files[1])
    assert run.meta["generation"] == 1 and run.meta["excitation"] == "optimized_contour"
    assert copy.meta["excitation"] == "optimized_contour_perturbed" and 2e-6 <= copy.meta["perturb_rms_m"] <= 3e-6
    assert check_limits(run.reference, machine.limits) == [] == check_limits(copy.reference, machine.limits)
    change = copy.reference.r - run.reference.r
    assert np.all(np.abs(change[0]) < 1e-9) and 1e-6 < np.sqrt(np.mean(change**2)) < 3e-6  # tapered to rest
    assert 2.0 <= run.meta["a_max_m_s2"] <= 3.0 and copy.meta["seed"] != run.meta["seed"]
    mtime = files[0].stat().st_mtime_ns
    files[1].unlink()  # a killed run: the copy is made again, the same, the first run kept
    again = generations.optimize_and_collect(default_models_dir(), tmp_path, machine, 1, 5, False, cfg)
    assert again == files and files[0].stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(read_run(files[1]).reference.r, copy.reference.r)


def test_generation_settings_refuse_what_cannot_work():
    cfg = GenerationSettings.load()
    assert cfg.perturb.copies >= 0 and cfg.further.epochs >= 1
    with pytest.raises(PrecompError, match="contours >= 1"):
        cfg.with_changes(contours=0)
    with pytest.raises(PrecompError, match="replay_fraction"):
        cfg.with_changes(further=FurtherSettings(epochs=1, lr=1e-3, replay_fraction=0.0, repeat=1))
    with pytest.raises(PrecompError, match="unknown setting"):
        cfg.with_changes(contour=3)


def test_train_further_continues_every_member_on_the_generation_runs(tmp_path):
    """A folder of two members per axis, trained further on its data plus generation runs: each member keeps its
    validation runs, moves from its weights, and the folder loads as an ensemble of the new generation."""
    from precomp.ident.ann import AxisModel
    from precomp.ident.bundle import ModelBundle
    from precomp.ident.io import read_metadata
    from precomp.logs import write_run
    from tests.ident.test_ann import NET, _machine_meta, _run

    meta = _machine_meta(load_preset())
    data = [tmp_path / "data" / f"run_{k}.mcap" for k in range(4)]
    gens = [tmp_path / "gen" / f"gen1_{k:05d}.mcap" for k in range(2)]
    for k, path in enumerate(data + gens):
        path.parent.mkdir(exist_ok=True)
        write_run(_run(500, 10 + k, meta=meta), path)
    first = tmp_path / "gen1"
    generations.train(data, first, members=2, progress=False, epochs=1, **NET)
    out = tmp_path / "gen2"
    further = FurtherSettings(epochs=1, lr=1e-3, replay_fraction=1.0, repeat=2)
    md = generations.train_further(first, out, data, gens, 2, further, workers=1, progress=False)
    assert md["generation"] == 2 and md["n_files"] == 6
    old = read_metadata(first / "metadata.json")
    for axis in ("x", "y"):
        for before, after in zip([old["axes"][axis], *old["axes"][axis]["members"]],
                                 [md["axes"][axis], *md["axes"][axis]["members"]], strict=True):  # fmt: skip
            assert after["validation"]["runs"] == before["validation"]["runs"]
            a, b = AxisModel.load(first / before["file"]), AxisModel.load(out / after["file"])
            record = b.meta["further_training"][0]
            assert record["generation"] == 2 and record["n_train_samples"] == (3 + 2 * 2) * 500
            assert not np.array_equal(a.numpy_weights()["layers"][0][0], b.numpy_weights()["layers"][0][0])
    bundle = ModelBundle.load(out, load_machine("xy_linear_motor"), require_lti=False)
    assert len(bundle.ann["y"].members) == 2


def test_generation_contours_are_seeded_closed_and_in_the_workspace():
    limits = load_machine("xy_linear_motor").limits
    cfg = GenerationSettings.load().with_changes(contours=5, contour_radius_m=(0.01, 0.05), amax_m_s2=(0.3, 4.0))
    a = generations.generation_contours(np.random.default_rng(1), limits, cfg)
    b = generations.generation_contours(np.random.default_rng(1), limits, cfg)
    assert len(a) == 5
    for (ca, aa), (cb, ab) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ca.points, cb.points)
        assert aa == ab and 0.3 <= aa <= 4.0
        assert ca.signed_area > 0
        assert np.all(ca.points >= limits.position_m[:, 0]) and np.all(ca.points <= limits.position_m[:, 1])


def test_rectilinear_fraction_makes_axis_parallel_contours_and_zero_leaves_the_draw_alone():
    """rectilinear_fraction 1: every edge of every contour is axis-parallel (one axis at rest along it); 0: the
    contours of the settings before the key (the shipped networks' generation), none of them rectilinear; the
    default mixes both."""
    limits = load_machine("xy_linear_motor").limits
    mixed = generations.generation_contours(
        np.random.default_rng(3), limits, GenerationSettings.load().with_changes(contours=40)
    )
    cfg = GenerationSettings.load().with_changes(contours=6, rectilinear_fraction=0.0)

    def axis_parallel(contour) -> bool:
        d = np.diff(np.vstack([contour.points, contour.points[:1]]), axis=0)
        straight = np.hypot(*d.T) > 1e-4  # fillet arcs are sampled finely; edges are long
        return bool(np.all(np.min(np.abs(d[straight]), axis=1) < 1e-9))

    rect = generations.generation_contours(np.random.default_rng(3), limits, cfg.with_changes(rectilinear_fraction=1))
    plain = generations.generation_contours(np.random.default_rng(3), limits, cfg)
    assert all(axis_parallel(c) for c, _ in rect)
    assert not any(axis_parallel(c) for c, _ in plain)
    rng = np.random.default_rng(3)  # the draw of a star-shaped contour, by hand: what fraction 0 must give
    margin = generations.excite.load_config().workspace_margin_m
    radius = generations.excite.log_uniform(rng, cfg.contour_radius_m)
    lo, hi = limits.position_m[:, 0] + margin, limits.position_m[:, 1] - margin
    centre = np.array([rng.uniform(lo[i] + radius, hi[i] - radius) for i in range(2)])
    pts = generations.excite.random_contour(rng, centre, radius)[:-1]
    first = plain[0][0].points  # the same points, perhaps reversed to run counter-clockwise
    np.testing.assert_array_equal(np.sort(first, axis=0), np.sort(pts, axis=0))
    assert 10 <= sum(axis_parallel(c) for c, _ in mixed) <= 30  # the default's share, 0.5, of 40
    with pytest.raises(PrecompError, match="rectilinear_fraction"):
        cfg.with_changes(rectilinear_fraction=1.5)


def test_a_generation_records_the_settings_it_was_made_with(tmp_path):
    """The whole loop, one contour: the shipped networks stand for generation 1, optimise a contour drawn under the
    settings given, and the folder's metadata.json says which settings those were."""
    pytest.importorskip("casadi")
    import shutil

    from precomp.ident.bundle import ModelBundle
    from precomp.ident.io import read_metadata
    from precomp.logs import write_run
    from tests.ident.test_ann import _machine_meta, _run

    meta = _machine_meta(load_preset())
    data = [tmp_path / "data" / f"run_{k}.mcap" for k in range(2)]
    for k, path in enumerate(data):
        path.parent.mkdir(exist_ok=True)
        write_run(_run(600, 20 + k, meta=meta), path)
    first = tmp_path / "gen1"
    shutil.copytree(default_models_dir(), first, ignore=shutil.ignore_patterns("feedforward"))
    further = FurtherSettings(epochs=1, lr=1e-5, replay_fraction=1.0, repeat=1)
    cfg = GenerationSettings.load().with_changes(contours=1, rectilinear_fraction=1.0, further=further)
    cfg = cfg.with_changes(perturb=PerturbSettings(copies=0, rms_m=cfg.perturb.rms_m, width_s=cfg.perturb.width_s))
    out = tmp_path / "gen2"
    generations.train(data, out, generations=2, initial_models=first, seed=0, config=cfg, progress=False)
    recorded = read_metadata(out / "metadata.json")
    settings = recorded["generation_settings"]
    assert recorded["generation"] == 2
    assert settings["rectilinear_fraction"] == 1.0 and settings["contours"] == 1 and settings["perturb"]["copies"] == 0
    assert len(list((out / "generation_1").glob("*.mcap"))) == 1
    assert len(ModelBundle.load(out, load_machine("xy_linear_motor")).ann["x"].members) == 3  # the folder still loads


def test_generations_need_the_lti_model_before_any_training(tmp_path):
    """The generations optimise parts: without an LTI model in the output folder they stop at once, not after
    generation 1's training."""
    from precomp.logs import write_run
    from tests.ident.test_ann import NET, _machine_meta, _run

    meta = _machine_meta(load_preset())
    data = [tmp_path / "data" / f"run_{k}.mcap" for k in range(2)]
    for k, path in enumerate(data):
        path.parent.mkdir(exist_ok=True)
        write_run(_run(300, k, meta=meta), path)
    with pytest.raises(PrecompError, match="no LTI model"):
        generations.train(data, tmp_path / "models", generations=2, progress=False, epochs=1, **NET)
    assert not (tmp_path / "models").exists()
    with pytest.raises(PrecompError, match="brings its own ensemble members"):
        generations.train(data, tmp_path / "m", generations=2, initial_models=tmp_path, members=2, progress=False)
