"""The roll filter (gabl_core/runtime/roll_filter.py): the photometric roll integrated over frames."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gabl_core.runtime.photometric import roll_of_shift
from gabl_core.runtime.roll_filter import RollFilter, RollFilterConfig, subbin_peak, twist_about_z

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


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_a_new_anchor_carries_the_belief_into_its_own_roll(tilt_deg):
    """The belief is the camera's: when the selected anchor turns by 40 degrees about its axis (and tilts),
    the roll relative to it turns so that the camera's up direction stays (the twist of the rotation
    between the two anchors)."""
    rng = np.random.default_rng(1)
    f = RollFilter(M, RollFilterConfig(enabled=True, sharpness=10.0, diffusion_deg=0.5, odometry=False))
    R0, Q = np.eye(3), np.zeros((3, M))
    for _ in range(30):
        r0 = f.update(_curve(0.7, rng), R0, Q)
    R1 = Rotation.from_euler("xz", [tilt_deg, 40], degrees=True).as_matrix()
    r1 = f.update(np.zeros(M), R1, Q)                   # no shading: the belief alone
    cam0 = R0 @ Rotation.from_rotvec([0, 0, r0]).as_matrix()
    cam1 = R1 @ Rotation.from_rotvec([0, 0, r1]).as_matrix()
    assert np.degrees(np.arccos(np.clip((np.trace(cam0.T @ cam1) - 1) / 2, -1, 1))) < tilt_deg + 1.0
    assert _err_deg(twist_about_z(cam0.T @ cam1), 0.0) < 1.0     # no turn about the axis


def test_odometry_measures_the_frames_turn():
    """Ring descriptors turned by m bins of image angle: the camera turned by roll_of_shift(m)."""
    rng = np.random.default_rng(2)
    Q0 = rng.normal(size=(6, M))
    f = RollFilter(M, RollFilterConfig(enabled=True))
    assert f.frame_roll(Q0) == 0.0                        # no previous frame
    f.Q_prev = Q0
    for m in (3, -5):
        assert _err_deg(f.frame_roll(np.roll(Q0, m, axis=1)), float(roll_of_shift(m, M))) < 1e-6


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
    # a turn about z, then a tilt in the camera's own frame: the twist is the turn
    assert twist_about_z(Rotation.from_euler("zx", [30, 20], degrees=True).as_matrix()) == pytest.approx(np.radians(30))
    assert twist_about_z(Rotation.from_euler("z", -170, degrees=True).as_matrix()) == pytest.approx(np.radians(-170))
    c = np.exp(-0.5 * ((np.arange(M) - 10.3) / 2) ** 2)
    assert subbin_peak(c) == pytest.approx(10.3, abs=0.05)


def test_the_prediction_turns_and_spreads_the_belief_exactly():
    """A belief at roll r, turned by t, is centred at r + t (fractional bins too); its spread grows by
    diffusion_deg per frame, also below one bin; the mass stays 1 (within the ringing clipped below 0)."""
    f = RollFilter(M, RollFilterConfig(enabled=True, diffusion_deg=1.0))
    a = -np.arange(M) * BIN                                  # the roll of each bin
    b = np.exp(-0.5 * (np.angle(np.exp(1j * (a - 0.4))) / np.radians(6.0)) ** 2)
    b /= b.sum()
    p = f.predict(b, np.radians(2.0))                         # 2 degrees: a third of a bin
    mean = float(np.angle(np.sum(p * np.exp(1j * a))))       # the circular mean
    assert _err_deg(mean, 0.4 + np.radians(2.0)) < 0.05 and p.sum() == pytest.approx(1.0, abs=0.01)
    spread = lambda x: np.degrees(np.sqrt(np.sum(x * np.angle(np.exp(1j * (a - 0.4))) ** 2)))   # noqa: E731
    assert spread(f.predict(b, 0.0)) ** 2 == pytest.approx(spread(b) ** 2 + 1.0, rel=0.02)


@pytest.mark.parametrize("bad", [dict(sharpness=0.0), dict(sharpness=float("nan")), dict(diffusion_deg=-1.0)])
def test_bad_numbers_are_refused(bad):
    with pytest.raises(ValueError, match="RollFilterConfig"):
        RollFilterConfig(**bad)
