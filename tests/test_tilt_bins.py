"""The tilt probe (`scripts/probes/tilt_bins.py`, docs/model.md "View sets"): real rendering of the Y airway
of conftest, the shipped model."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gabl_core.prior.build import render_depths

ROOT = Path(__file__).resolve().parents[1]
TILTS = np.array([0.0, 3.0, 7.0, 15.0, 25.0, 40.0])


def _probe():
    spec = importlib.util.spec_from_file_location("tilt_bins", ROOT / "scripts/probes/tilt_bins.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tilted_case(y_prior, tmp_path_factory):
    """One case whose frames sit on anchor 5, 9 and 20 of the rendered Y prior, turned by TILTS about the camera x."""
    mesh, bundle = y_prior
    poses, intr = bundle.anchor_poses, bundle.intrinsics
    frames = []
    for k in (5, 9, 20):
        for deg in TILTS:
            T = poses[k].copy()
            T[:3, :3] = T[:3, :3] @ Rotation.from_euler("x", deg, degrees=True).as_matrix()
            frames.append(T)
    frames = np.stack(frames)
    case = tmp_path_factory.mktemp("tilt") / "case_0000"
    case.mkdir()
    bundle.save(case / "prior.npz")
    np.save(case / "poses.npy", frames)
    np.save(case / "depth.npy", render_depths(mesh, frames, intr, progress=False).astype(np.float16))
    np.save(case / "rgb.npy", np.random.default_rng(0).integers(0, 256, (len(frames), 128, 128, 3), dtype=np.uint8))
    (case / "meta.json").write_text(json.dumps({"num_frames": len(frames)}))
    return case, bundle, frames


def test_tilt_is_the_angle_to_the_nearest_anchor_axis(tilted_case):
    case, bundle, frames = tilted_case
    tilt, e_oracle, e_model = _probe().frame_errors(case)
    np.testing.assert_allclose(tilt, np.tile(TILTS, 3), atol=1e-3)
    assert e_oracle.shape == e_model.shape == (len(frames),)
    # The errors are distances from the camera to an anchor of this prior (its own or another).
    d = np.linalg.norm(bundle.anchor_positions[None] - frames[:, None, :3, 3], axis=2)
    for e in (e_oracle, e_model):
        assert np.all(np.min(np.abs(d - e[:, None]), axis=1) < 1e-4)
    # An untilted frame's depth map is its anchor's own, and the oracle finds that anchor. Tilted 15 degrees
    # or more, the view matches no look-at anchor's and the oracle lands elsewhere: the effect the probe bins.
    assert np.all(e_oracle[tilt == 0] < 1e-4)
    assert np.all(e_oracle[tilt >= 15] > 10)


def test_table_partitions_the_frames_into_bins(tilted_case):
    probe = _probe()
    tilt = np.tile(TILTS, 3)
    e = np.tile(np.array([1.0, 2.0, 12.0, 30.0, 5.0, 50.0]), 3)
    rows = probe.table(tilt, e, 2 * e)
    assert len(rows) == 1 + len(probe.BINS) + 1  # header, every bin (each holds frames here), all
    shares = [float(r.split()[1]) for r in rows[1:-1]]
    assert sum(shares) == pytest.approx(100.0, abs=0.2)
    first, last = rows[1].split(), rows[-1].split()
    assert first[0] == "0-5" and float(first[2]) == pytest.approx(1.5) and float(first[3]) == 100.0
    assert float(first[4]) == pytest.approx(3.0)
    assert last[0] == "0-180" and float(last[1]) == 100.0 and float(last[3]) == pytest.approx(100 * 3 / 6, abs=0.05)


def test_a_case_missing_a_file_is_a_clear_error(tilted_case, tmp_path, monkeypatch, capsys):
    case = tmp_path / "case_0000"
    case.mkdir()
    for f in ("meta.json", "prior.npz", "poses.npy", "rgb.npy"):   # no depth.npy
        (case / f).symlink_to(tilted_case[0] / f)
    monkeypatch.setattr("sys.argv", ["tilt_bins.py", str(tmp_path)])
    assert _probe().main() == 2
    err = capsys.readouterr().err
    assert "lacks depth.npy" in err and "gabl simulate" in err and "Traceback" not in err
