"""The fusion rule (paper, Inference Strategy): every branch."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gabl_core.geometry import make_pose
from gabl_core.runtime.fusion import Fusion, FusionConfig, discrepancy

CONF = FusionConfig(base_mm=5.0, slope_mm=1.0, rot_weight_mm_per_deg=0.1)


def pose(x=0.0, deg=0.0):
    return make_pose(Rotation.from_euler("z", deg, degrees=True).as_matrix(), [x, 0, 0])


def test_discrepancy_adds_weighted_rotation():
    assert discrepancy(pose(0), pose(3), 0.1) == pytest.approx(3.0)
    assert discrepancy(pose(0), pose(0, 20), 0.1) == pytest.approx(2.0)
    assert discrepancy(pose(0), pose(3, 20), 0.5) == pytest.approx(13.0)


def test_first_frame_is_detected_even_when_far():
    f = Fusion(CONF)
    T, mode, tau = f.update(pose(0), pose(100))
    assert mode == "detect" and np.allclose(T, pose(0)) and tau == 5.0
    T, mode, _ = Fusion(CONF).update(pose(1), None)
    assert mode == "detect" and np.allclose(T, pose(1))


def test_agreement_detects_and_keeps_base():
    f = Fusion(CONF)
    f.update(pose(0), None)
    T, mode, tau = f.update(pose(4.9), pose(0))
    assert mode == "detect" and np.allclose(T, pose(4.9)) and tau == 5.0 and f.threshold_mm == 5.0


def test_disagreement_tracks_and_threshold_grows_linearly_then_resets():
    f = Fusion(CONF)
    f.update(pose(0), None)
    taus = []
    for _ in range(3):  # detection 7 mm away from the track: 7 > 5, 6 -> track; 7 > 7 is false -> detect
        T, mode, tau = f.update(pose(7), pose(0))
        taus.append((mode, tau))
    assert taus == [("track", 5.0), ("track", 6.0), ("detect", 7.0)]
    assert np.allclose(T, pose(7)) and f.threshold_mm == 5.0


def test_rotation_alone_can_trigger_tracking():
    f = Fusion(CONF)
    f.update(pose(0), None)
    T, mode, _ = f.update(pose(0, 60), pose(0))   # 60 deg * 0.1 = 6 mm > 5
    assert mode == "track" and np.allclose(T, pose(0))


def test_reset_returns_to_first_frame_behaviour():
    f = Fusion(CONF)
    f.update(pose(0), None)
    f.update(pose(50), pose(0))
    assert f.threshold_mm == 6.0
    f.reset()
    T, mode, tau = f.update(pose(50), pose(0))
    assert mode == "detect" and tau == 5.0


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="slope_mm"):
        FusionConfig(slope_mm=-1.0)
