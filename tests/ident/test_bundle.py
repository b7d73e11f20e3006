"""Model folders (precomp.ident.bundle): checksums and axes recorded in metadata.json, checked at load."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest

from precomp.errors import PrecompError
from precomp.ident.bundle import ModelBundle, add_checksums

torch = pytest.importorskip("torch")

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def machine():
    from precomp.machine import load_machine

    return load_machine("xy_linear_motor")


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    out = tmp_path / "models"
    out.mkdir()
    for path in [*(REPO / "models").glob("ann_*.pt"), REPO / "models" / "lti.json", REPO / "models" / "metadata.json"]:
        shutil.copy(path, out / path.name)
    return out


def test_shipped_models_load_and_record_their_checksums(machine) -> None:
    bundle = ModelBundle.load(REPO / "models", machine)
    meta = json.loads((REPO / "models" / "metadata.json").read_text())
    assert all(meta["axes"][a]["checksum"].startswith("sha256:") for a in ("x", "y"))
    assert json.loads((REPO / "models" / "lti.json").read_text())["checksum"].startswith("sha256:")
    assert bundle.rate_hz == 400.0
    # the shipped models are the mean of three networks per axis (seeds 0, 1, 2), each checked at load
    assert all([m.seed for m in bundle.ann[a].members] == [0, 1, 2] for a in ("x", "y"))


def _swap(f: Path) -> None:
    os.replace(f / "ann_x.pt", f / "tmp.pt")
    os.replace(f / "ann_y.pt", f / "ann_x.pt")
    os.replace(f / "tmp.pt", f / "ann_y.pt")


def _corrupt(f: Path) -> None:
    data = bytearray((f / "ann_x.pt").read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(range(64))
    (f / "ann_x.pt").write_bytes(bytes(data))


def _edit_state(f: Path, change) -> None:
    state = torch.load(f / "ann_x.pt", weights_only=True)
    change(state)
    torch.save(state, f / "ann_x.pt")


def _resize(state) -> None:
    state["state_dict"]["mlp.0.weight"] = torch.zeros(10, 10)


def _nan(state) -> None:
    state["state_dict"]["mlp.0.weight"][0, 0] = float("nan")


def _edit_lti(folder: Path) -> None:
    """One entry of A changed in the last digits, the checksum left as it was."""
    obj = json.loads((folder / "lti.json").read_text())
    obj["A"][0][0] *= 1 + 1e-9
    (folder / "lti.json").write_text(json.dumps(obj))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_swap, "ann_x.pt: holds the model of axis 'y', expected axis 'x'"),
        (_corrupt, "ann_x.pt: "),
        # the file's own checksum (files written since it exists, the shipped ones too) or metadata.json's
        (
            lambda f: _edit_state(f, _resize),
            "ann_x.pt: the model(?:'s content)? does not match (?:the|its own) checksum",
        ),
        (lambda f: _edit_state(f, _nan), "ann_x.pt: the model(?:'s content)? does not match (?:the|its own) checksum"),
        (lambda f: (f / "lti.json").write_bytes(os.urandom(300)), "lti.json: cannot read LTI model"),
        (_edit_lti, "lti.json: the model's content does not match its own checksum"),
    ],
)
def test_damaged_or_swapped_models_are_refused_naming_the_file(folder: Path, machine, damage, message) -> None:
    damage(folder)
    with pytest.raises(PrecompError, match=message if "(?:" in message else re.escape(message)) as info:
        ModelBundle.load(folder, machine)
    assert "\n" not in str(info.value)


def test_resized_or_nan_tensor_without_checksums_is_refused(folder: Path) -> None:
    from precomp.ident.ann import AxisModel

    for change, message in ((_resize, "not a usable precomp ANN model"), (_nan, "holds NaN or infinite values")):
        state = torch.load(REPO / "models" / "ann_x.pt", weights_only=True)
        state["meta"].pop("checksum", None)  # a file from before the checksums
        change(state)
        with pytest.raises(PrecompError, match=message):
            AxisModel.from_state(state, source="ann_x.pt")


def test_model_for_another_machine_is_refused(folder: Path) -> None:
    from precomp.machine import load_machine

    with pytest.raises(PrecompError, match="ann_x.pt|models made for"):
        ModelBundle.load(folder, load_machine("ball_screw_feed_drive"))


def test_metadata_without_checksums_is_refused_until_they_are_added(folder: Path, machine) -> None:
    meta = json.loads((folder / "metadata.json").read_text())
    weights = (folder / "ann_x.pt").read_bytes()
    del meta["axes"]["x"]["checksum"]
    (folder / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(PrecompError, match="records no checksum for ann_x.pt"):
        ModelBundle.load(folder, machine)
    add_checksums(folder)
    assert ModelBundle.load(folder, machine).axes == ("x", "y")
    assert (folder / "ann_x.pt").read_bytes() == weights  # only the metadata was rewritten


def test_members_listed_in_metadata_load_as_an_ensemble_and_are_checked(folder: Path, machine) -> None:
    import numpy as np

    from precomp.ident.ann import AxisModel, save_members
    from precomp.ident.ensemble import EnsembleAxisModel

    meta = json.loads((folder / "metadata.json").read_text())
    for a in ("x", "y"):  # the shipped folder's members out: one network per axis
        for m in meta["axes"][a].pop("members", []):
            (folder / m["file"]).unlink()
    (folder / "metadata.json").write_text(json.dumps(meta))
    single = ModelBundle.load(folder, machine)
    assert not isinstance(single.ann["x"], EnsembleAxisModel)
    members = {a: [AxisModel.load(folder / f"ann_{a}.pt")] for a in ("x", "y")}
    save_members(members, folder, [])
    assert sorted(p.name for p in folder.glob("ann_*.pt")) == ["ann_x.pt", "ann_x_1.pt", "ann_y.pt", "ann_y_1.pt"]
    bundle = ModelBundle.load(folder, machine)
    assert all(isinstance(bundle.ann[a], EnsembleAxisModel) and len(bundle.ann[a]) == 2 for a in ("x", "y"))
    r = np.linspace(0.0, 0.01, 300)
    np.testing.assert_allclose(bundle.ann["x"].predict(r), single.ann["x"].predict(r), rtol=0, atol=1e-15)
    meta_path = folder / "metadata.json"
    meta = json.loads(meta_path.read_text())
    meta["axes"]["x"]["members"][0]["checksum"] = "sha256:" + "0" * 64
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(PrecompError, match="ann_x_1.pt: the model does not match the checksum"):
        ModelBundle.load(folder, machine)
    meta["axes"]["x"]["members"][0]["file"] = "../ann_x.pt"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(PrecompError, match="is not an ann_x_<k>.pt here"):
        ModelBundle.load(folder, machine)
