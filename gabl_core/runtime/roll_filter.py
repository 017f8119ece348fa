"""A Bayes filter over the scope's roll: the photometric match's roll, integrated over time.

Not in the paper. One frame's shading says little about the roll: an airway's cross-section is nearly
round, so the match's correlation over the roll (photometric.py) is flat with a weak, often wrong peak.
But the scope twists smoothly (a physician turns it by hand), so weak evidence adds up over frames:

    b_t(theta) ∝ exp(sharpness * corr_t(theta)) * (G_sigma * shift(b_{t-1}, alpha_t + delta_t))(theta)

over `angles` bins of theta, the roll relative to the selected anchor k_t. The previous belief is carried
into anchor k_t's roll by alpha_t, the twist about the optical axis between anchor k_{t-1} and k_t, and by
delta_t, the roll the frame turned since the last (odometry: the best circular shift between the two
frames' ring descriptors). G_sigma is a wrapped Gaussian of diffusion_deg per frame: the odometry's error
and the tilt the shift does not see. The shift and G_sigma are one product over the belief's spectrum, so
fractional shifts and a sigma under one bin need no interpolation (the band-limited shift: a sharp belief
rings a little). The output is the belief's mode.

Measured on the validation airways and not adopted: off by default (docs/model.md, "The roll filter").
Cost per frame: three FFTs over [rings, angles] (the odometry) and two over [angles].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .photometric import anchor_spectra, ring_correlation, roll_of_shift


@dataclass(frozen=True)
class RollFilterConfig:
    """Numbers of the roll filter (docs/model.md, "The roll filter"): the best of the val2 grid, which was
    not good enough to turn it on. enabled False: each frame's own roll."""
    enabled: bool = False
    sharpness: float = 0.5         # likelihood exp(sharpness * corr) of the match's curve (corr in [-1, 1])
    diffusion_deg: float = 2.0     # random-walk std per frame after the odometry (roll rate ~1 deg/frame)
    odometry: bool = True          # carry the belief by the frame-to-frame roll (else: by diffusion alone)

    def __post_init__(self):
        for name in ("sharpness", "diffusion_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"RollFilterConfig.{name} must be a finite number > 0, got {v}")


def twist_about_z(R: np.ndarray) -> float:
    """R: [3, 3] -> the angle (rad, in [-pi, pi]) of its twist about z (swing-twist decomposition): the roll
    that turns a camera most nearly into R's, whatever R's tilt."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    if abs(z) + abs(w) < 1e-12:    # a half turn about an axis in the xy plane: no twist to speak of
        return 0.0
    return float(np.angle(np.exp(2j * np.arctan2(z, w))))


def subbin_peak(c: np.ndarray) -> float:
    """c: [M] circular curve -> its peak position in bins, refined by a parabola through the top three."""
    M = len(c)
    m = int(np.argmax(c))
    l, r = c[(m - 1) % M], c[(m + 1) % M]
    den = l - 2 * c[m] + r
    return float(m + (0.5 * (l - r) / den if den < 0 else 0.0))


class RollFilter:
    """Stateful: `update` once per frame with the selected anchor's correlation curve; `reset` per video."""

    def __init__(self, angles: int, conf: RollFilterConfig = RollFilterConfig()):
        """angles: bins of the match's correlation curve (PhotometricConfig.angles)."""
        self.angles, self.conf = angles, conf
        self._freq = np.arange(angles // 2 + 1)
        # The wrapped Gaussian's spectrum: exp(-k^2 sigma^2 / 2) at frequency k (cycles per turn).
        self._diffusion_f = np.exp(-0.5 * (self._freq * np.radians(conf.diffusion_deg)) ** 2)
        self.reset()

    def reset(self) -> None:
        """Forget the video: no belief, no previous anchor or frame."""
        self.belief: np.ndarray | None = None    # [M] over the roll relative to self.R_anchor
        self.R_anchor: np.ndarray | None = None  # [3, 3] the previous frame's selected anchor rotation
        self.Q_prev: np.ndarray | None = None    # [R, M] the previous frame's ring descriptor

    def state(self) -> tuple:
        """What update() moves on (its arrays are replaced, never changed in place): for restore()."""
        return self.belief, self.R_anchor, self.Q_prev

    def restore(self, state: tuple) -> None:
        """Put back what state() gave (a frame that failed after the filter moved on)."""
        self.belief, self.R_anchor, self.Q_prev = state

    def predict(self, belief: np.ndarray, turn: float) -> np.ndarray:
        """belief: [M] over the roll (roll_of_shift's bins) -> [M] the belief of a camera turned by `turn`
        rad about its axis, diffused by G_sigma: one product over its spectrum."""
        M = self.angles
        shift = -turn * M / (2 * np.pi)   # roll_of_shift: a roll of +turn is a shift of -turn M / (2 pi) bins
        F = np.fft.rfft(belief) * np.exp(-2j * np.pi * self._freq * shift / M) * self._diffusion_f
        return np.maximum(np.fft.irfft(F, M), 0.0)   # a sharp belief rings a little below 0

    def frame_roll(self, Q: np.ndarray) -> float:
        """Q: [R, M] this frame's ring descriptor -> the camera's roll (rad) since the previous frame's
        (0 without one, or where either frame has no shading)."""
        if self.Q_prev is None or not Q.any() or not self.Q_prev.any():
            return 0.0
        c = ring_correlation(Q[None], anchor_spectra(self.Q_prev[None]), self.angles)[0, 0]
        m = subbin_peak(c)
        return float(roll_of_shift(m - self.angles if m > self.angles / 2 else m, self.angles))

    def update(self, corr: np.ndarray, R_anchor: np.ndarray, Q: np.ndarray) -> float:
        """corr: [M] the match's correlation of the selected anchor at every shift (photometric.py), R_anchor:
        [3, 3] that anchor's rotation, Q: [R, M] the frame's ring descriptor -> the filtered roll (rad)
        relative to R_anchor, as roll_of_shift gives it; NaN while there has been no frame with shading."""
        M = self.angles
        corr = np.asarray(corr, np.float64).reshape(M)
        if self.belief is None:
            prior = np.full(M, 1.0 / M)
        else:
            # The previous roll theta (rel. R_prev) as a roll rel. R_anchor: theta + alpha (+ the frame's turn).
            alpha = twist_about_z(R_anchor.T @ self.R_anchor)
            prior = self.predict(self.belief, alpha + (self.frame_roll(Q) if self.conf.odometry else 0.0))
        shaded = bool(np.any(corr != 0) and np.all(np.isfinite(corr)))
        b = prior * np.exp(self.conf.sharpness * (corr - corr.max())) if shaded else prior
        self.belief = b / b.sum() if b.sum() > 0 else np.full(M, 1.0 / M)
        self.R_anchor, self.Q_prev = np.array(R_anchor, np.float64), (Q if Q.any() else self.Q_prev)
        if not shaded and np.ptp(self.belief) == 0:
            return float("nan")
        m = subbin_peak(np.log(np.maximum(self.belief, 1e-300)))
        return float(roll_of_shift(m, M))
