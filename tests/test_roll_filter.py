"""The roll filter (gabl_core/runtime/roll_filter.py): the photometric roll integrated over frames."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gabl_core.runtime.photometric import roll_of_shift
from gabl_core.runtime.roll_filter import RollFilter, RollFilterConfig, circular_shift, subbin_peak, twist_about_z

M = 64
BIN = 2 * np.pi / M


def _curve(roll: float, rng: np.random.Generator, spurious: float = 0.0) -> np.ndarray:
    """[M] a correlation over the shifts with its peak at `roll` (roll_of_shift's convention), and with
    probability `spurious` a higher peak elsewhere (an outlier frame)."""
    a = -np.arange(M) * BIN                                  # the roll of each shift
    c = 0.5 * np.cos(a - roll)
    if rng.random() < spurious:
        c = c + 0.8 * np.exp(-0.5 * ((np.angle(np.exp(1j * (a - rng.uniform(0, 2 * np.pi))))) / 0.1) ** 2)
    return c


def _err_deg(a: float, b: float) -> float:
    return abs(np.degrees(np.angle(np.exp(1j * (a - b)))))


def test_the_filter_outvotes_outlier_frames():
    """Each frame's own peak is wrong (by over 20 degrees) on about a fifth of the frames, the filter's on under
    5%, and its mean error is under half."""
    rng = np.random.default_rng(0)
    f = RollFilter(M, RollFilterConfig(enabled=True, sharpness=2.0, odometry=False))
    R, Q = np.eye(3), np.zeros((3, M))
    own, filt = [], []
    for _ in range(120):
        c = _curve(1.0, rng, spurious=0.4)
        own.append(_err_deg(roll_of_shift(int(c.argmax()), M), 1.0))
        filt.append(_err_deg(f.update(c, R, Q), 1.0))
    own, filt = np.array(own[20:]), np.array(filt[20:])
    assert np.mean(own > 20) > 0.15 and np.mean(filt > 20) < 0.05
    assert filt.mean() < own.mean() / 2


def test_a_new_anchor_carries_the_belief_into_its_own_roll():
    """The belief is the camera's: when the selected anchor turns by alpha about its axis, the roll relative
    to it turns by -alpha, and the camera's rotation stays."""
    rng = np.random.default_rng(1)
    f = RollFilter(M, RollFilterConfig(enabled=True, sharpness=10.0, odometry=False))
    R0, Q = np.eye(3), np.zeros((3, M))
    for _ in range(30):
        r0 = f.update(_curve(0.7, rng), R0, Q)
    R1 = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    r1 = f.update(np.zeros(M), R1, Q)                   # no shading: the belief alone
    cam0 = R0 @ Rotation.from_rotvec([0, 0, r0]).as_matrix()
    cam1 = R1 @ Rotation.from_rotvec([0, 0, r1]).as_matrix()
    assert np.degrees(np.arccos(np.clip((np.trace(cam0.T @ cam1) - 1) / 2, -1, 1))) < 2.0


def test_odometry_measures_the_frames_turn():
    """Ring descriptors turned by m bins of image angle: the camera turned by roll_of_shift(m)."""
    rng = np.random.default_rng(2)
    Q0 = rng.normal(size=(6, M))
    f = RollFilter(M, RollFilterConfig(enabled=True))
    assert f.frame_roll(Q0) == 0.0                        # no previous frame
    f.Q_prev = Q0
    for m in (3, -5):
        assert _err_deg(f.frame_roll(np.roll(Q0, m, axis=1)), float(roll_of_shift(m, M))) < 1e-6
    half = circular_shift(Q0[0], 0.5)                     # a turn of half a bin, found between the bins
    f.Q_prev = Q0[:1]
    assert _err_deg(f.frame_roll(half[None]), float(roll_of_shift(0.5, M))) < 0.35 * np.degrees(BIN)


def test_odometry_follows_a_turning_scope_between_weak_frames():
    """The roll turns by 2 degrees a frame; the match sees it on every 10th frame only (flat curves
    between): with odometry the filter follows it, without it stays behind."""
    rng = np.random.default_rng(3)
    amp, phase = rng.normal(size=(6, 4)), rng.uniform(0, 2 * np.pi, (6, 4))   # a smooth pattern on 6 rings
    angle = np.arange(M) * BIN
    with_odo = RollFilter(M, RollFilterConfig(enabled=True, diffusion_deg=1.0))
    without = RollFilter(M, RollFilterConfig(enabled=True, diffusion_deg=1.0, odometry=False))
    R, errs = np.eye(3), {True: [], False: []}
    for t in range(60):
        roll = 0.3 + np.radians(2.0) * t
        # the frame's rings: the pattern at angle a + roll (roll_of_shift: a roll r is a shift of -r M / 2 pi bins)
        Q = np.einsum("rk,rka->ra", amp, np.cos(np.arange(1, 5)[None, :, None] * (angle + roll)
                                                 + phase[..., None]))
        c = _curve(roll, rng) if t % 10 == 0 else np.full(M, 1e-9)
        for odo, f in ((True, with_odo), (False, without)):
            errs[odo].append(_err_deg(f.update(c, R, Q), roll))
    assert np.max(errs[True][1:]) < 8 and np.mean(errs[False][20:]) > 2 * np.mean(errs[True][20:])


def test_no_shading_gives_no_roll_until_a_shaded_frame():
    f = RollFilter(M, RollFilterConfig(enabled=True))
    R, Q = np.eye(3), np.zeros((3, M))
    assert np.isnan(f.update(np.zeros(M), R, Q))
    r = f.update(_curve(-2.0, np.random.default_rng(4)), R, Q)
    assert _err_deg(r, -2.0) < np.degrees(BIN)
    f.reset()
    assert f.belief is None and np.isnan(f.update(np.zeros(M), R, Q))


def test_helpers():
    assert twist_about_z(Rotation.from_euler("zx", [30, 20], degrees=True).as_matrix()) == pytest.approx(np.radians(30), abs=0.06)
    assert twist_about_z(Rotation.from_euler("z", -170, degrees=True).as_matrix()) == pytest.approx(np.radians(-170))
    c = np.exp(-0.5 * ((np.arange(M) - 10.3) / 2) ** 2)
    assert subbin_peak(c) == pytest.approx(10.3, abs=0.05)
    b = np.zeros(M)
    b[5] = 1
    assert np.allclose(circular_shift(b, 2.0)[7], 1) and circular_shift(b, -6.0)[M - 1] == pytest.approx(1)


@pytest.mark.parametrize("bad", [dict(sharpness=0.0), dict(sharpness=float("nan")), dict(diffusion_deg=-1.0)])
def test_bad_numbers_are_refused(bad):
    with pytest.raises(ValueError, match="RollFilterConfig"):
        RollFilterConfig(**bad)
