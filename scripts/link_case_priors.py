"""A view folder for a re-rendered dataset: its cases' files linked, with the priors of an older view folder of
the same cases (a prior depends on the airway alone, not on how the video was rendered).

    python scripts/link_case_priors.py NEW OLD_VIEWS DST
    e.g. python scripts/link_case_priors.py data/r3/val3_ct_20s data/val3_ct_20s_views data/r3/val3_ct_20s_views

Each case is checked first: the same airway (sha256) in NEW's meta.json, OLD_VIEWS' meta.json and the prior's
source, and the same poses. The reproducible way, without OLD_VIEWS, is scripts/rebuild_case_priors.sh (it builds
the priors again: minutes a case).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(new: Path, old: Path, dst: Path) -> int:
    from gabl_core.prior.bundle import PriorBundle

    cases = sorted(new.glob("case_*"))
    if not cases:
        sys.exit(f"{new} holds no case_* folder")
    for case in cases:   # every check before anything is written
        o = old / case.name
        missing = [str(f) for f in (case / "meta.json", case / "poses.npy", o / "meta.json", o / "poses.npy",
                                    o / "prior.npz") if not f.is_file()]
        if missing:
            sys.exit(f"missing: {', '.join(missing)} (NEW and OLD_VIEWS must hold the same complete cases)")
        sha = json.loads((case / "meta.json").read_text())["airway"]["sha256"]
        if json.loads((o / "meta.json").read_text())["airway"]["sha256"] != sha:
            sys.exit(f"{case} and {o} show other airways")
        if not np.array_equal(np.load(case / "poses.npy"), np.load(o / "poses.npy")):
            sys.exit(f"{case} and {o} have other poses")
        if PriorBundle.load(o / "prior.npz").source.get("sha256") != sha:
            sys.exit(f"{o}/prior.npz was built from another airway")
    for case in cases:
        d = dst / case.name
        d.mkdir(parents=True, exist_ok=True)
        for f in case.iterdir():
            if f.name not in ("prior.npz", "meta.json") and not (d / f.name).exists():
                os.symlink(f.resolve(), d / f.name)
        if not (d / "prior.npz").exists():
            os.symlink((old / case.name / "prior.npz").resolve(), d / "prior.npz")
        if not (d / "meta.json").exists():   # last: a case is complete once its meta.json is there
            os.symlink((case / "meta.json").resolve(), d / "meta.json")
        print(f"{d}: {case.name}'s files, {old / case.name}'s prior")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    sys.exit(main(*(Path(p) for p in sys.argv[1:])))
