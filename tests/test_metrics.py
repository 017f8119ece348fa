"""Metrics with known values (paper sec. 4.1 + branch accuracy)."""
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))
from runtime_fixtures import y_tree  # noqa: E402

from gabl_core.geometry import make_pose  # noqa: E402
from gabl_core.runtime.metrics import axis_errors, rotation_errors, summarize, translation_errors  # noqa: E402


def poses(xyz, deg=None):
    xyz = np.asarray(xyz, float)
    deg = np.zeros(len(xyz)) if deg is None else np.asarray(deg, float)
    R = Rotation.from_euler("x", deg[:, None], degrees=True).as_matrix()
    return make_pose(R, xyz)


def test_errors_and_summary_known_values():
    gt = poses([[0, 0, 10], [0, 0, 20], [0, 0, 30], [0, 0, 40]])
    est = poses([[3, 0, 10], [0, 4, 20], [0, 0, 37], [0, 0, 52]], deg=[0, 90, 30, 0])
    assert np.allclose(translation_errors(est, gt), [3, 4, 7, 12])
    assert np.allclose(rotation_errors(est, gt), [0, 90, 30, 0])
    s = summarize(est, gt)
    assert s["frames"] == 4
    assert s["ATE_trans"] == pytest.approx(6.5) and s["ATE_rot"] == pytest.approx(30.0)
    assert s["SR-5"] == pytest.approx(50.0) and s["SR-10"] == pytest.approx(75.0)
    assert "branch_acc" not in s
    # turns about x tilt the optical axis by the same angle; a roll about z does not move it
    assert np.allclose(axis_errors(est, gt), [0, 90, 30, 0]) and s["axis_err"] == pytest.approx(30.0)
    rolled = make_pose(Rotation.from_euler("z", [[0], [45], [170], [90]], degrees=True).as_matrix(), gt[:, :3, 3])
    assert np.allclose(axis_errors(rolled, gt), 0, atol=1e-6)
    assert np.allclose(rotation_errors(rolled, gt), [0, 45, 170, 90])


def test_branch_accuracy_uses_nearest_branch():
    tree = y_tree()  # trachea (0) along +z to 60 mm, right (1) towards -x, left (2) towards +x
    gt = poses([[0, 0, 20], [-15, 0, 78], [15, 0, 78], [0, 0, 30]])
    est = poses([[0, 1, 20], [-14, 0, 77], [-15, 0, 78], [16, 0, 79]])
    s = summarize(est, gt, tree, branch_gt=np.array([0, 1, 2, 0]))
    assert s["branch_acc"] == pytest.approx(50.0)
    assert summarize(est, gt, tree)["branch_acc"] == pytest.approx(50.0)  # true branch from the gt centres


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError, match="N, 4, 4"):
        summarize(np.zeros((3, 4, 4)), np.zeros((2, 4, 4)))
