"""Make a model folder an ensemble: the ANNs of other folders (trained on the same machine from other seeds) become
its members, ``ann_<axis>_<k>.pt`` listed in its ``metadata.json`` (precomp.ident.ann.save_members).

    python scripts/add_members.py MODELS_DIR MEMBER_DIR [MEMBER_DIR ...] --data DATA_DIR

``precomp train --members K`` trains a whole ensemble at once; this script adds members to a folder that already
exists (e.g. the shipped models, without retraining them). ``--data``: the runs the members were trained on (their
hash is recorded). Members made for another machine than the folder's are refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from precomp.errors import PrecompError
from precomp.ident.ann import AxisModel, save_members
from precomp.ident.bundle import ModelBundle
from precomp.ident.io import expand_data_paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("models", type=Path, help="the model folder that gets the members")
    ap.add_argument("members", type=Path, nargs="+", help="model folders whose ANNs become members")
    ap.add_argument("--data", type=Path, nargs="+", required=True, help="the runs the members were trained on")
    args = ap.parse_args(argv)
    try:
        machine, bundle = ModelBundle.load_with_machine(args.models, require_lti=False)
        members = {
            a: [AxisModel.load(folder / f"ann_{a}.pt", machine=machine, axis=a) for folder in args.members]
            for a in bundle.axes
        }
        meta = save_members(members, args.models, expand_data_paths(args.data, ".mcap"))
    except PrecompError as exc:
        print(f"add_members.py: error: {exc}", file=sys.stderr)
        return 2
    for entry in meta["axes"].values():
        for m in entry.get("members", []):
            print(f"{args.models}/{m['file']} seed {m['seed']} {m['checksum']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
