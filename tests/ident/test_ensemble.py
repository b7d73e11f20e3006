"""Several ANNs of one axis as one model (precomp.ident.ensemble): the mean, its Jacobian, the spread."""

from __future__ import annotations

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.ident import ann
from precomp.ident.ensemble import EnsembleAxisModel
from tests.ident.test_ann import SMALL, _reference, _run

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def members() -> list[ann.AxisModel]:
    runs = [_run(800, seed) for seed in range(4)]
    return [ann.AxisModel(epochs=2, seed=s, **SMALL).fit(runs, "x") for s in (0, 1)]


def test_the_ensemble_is_the_mean_of_its_members_and_so_is_its_jacobian(members):
    ens = EnsembleAxisModel(members)
    r = _reference(150, 7, amp=0.01)
    preds = np.array([m.predict(r) for m in members])
    assert np.max(np.abs(preds[0] - preds[1])) > 1e-9  # two seeds, two models
    np.testing.assert_allclose(ens.predict(r), preds.mean(axis=0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(ens.spread(r), preds.std(axis=0), rtol=0, atol=1e-15)
    band = np.mean([m.jacobian(r, dense=False) for m in members], axis=0)
    np.testing.assert_allclose(ens.jacobian(r, dense=False), band, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ens.jacobian(r), ann.band_to_dense(band, ens.lag), rtol=0, atol=1e-15)
    one = EnsembleAxisModel(members[:1])
    np.testing.assert_array_equal(one.predict(r), members[0].predict(r))
    assert ens.validation_ == members[0].validation_ and len(ens) == 2


def test_members_of_another_shape_are_refused(members):
    other = ann.AxisModel(epochs=1, seed=0, **{**SMALL, "history": 30}).fit([_run(800, s) for s in range(3)], "x")
    with pytest.raises(PrecompError, match="differ in history"):
        EnsembleAxisModel([members[0], other])
    with pytest.raises(PrecompError, match="at least one"):
        EnsembleAxisModel([])
