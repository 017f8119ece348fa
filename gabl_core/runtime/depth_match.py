"""The depth match: a frame's depth map against every anchor's, at every roll (not in the paper).

Each depth map, the frame's (the depth network's, or the simulator's exact one for the depth-oracle) and
every anchor's (the prior's), is sampled as log(1 + d / 10 mm) on polar rings around the principal point.
A frame's distance to anchor k is the squared difference of the two at the best roll (one FFT over the
angle gives every roll at once):

    d2[k] = min_m  sum_r,a (Q[r, a + m] - A_k[r, a])^2  -  lam * R * M * (mean Q - mean A_k)^2
    score[k] = -d2[k] / tau

lam (`offset_invariance`) 0 keeps the whole difference; 1 drops the mean offset of the two maps (the mean
does not depend on the roll, so the best roll is the same), which is what a depth network that misjudges the
airway's size gets wrong most: it reads a wide real trachea as a narrow one nearer. Measured with the shipped
network it loses (val3: 28.99 mm at 1, 16.38 at 0.5, 14.10 at 0), so it is off by default (docs/model.md,
"Twenty-sixth session").

The score is a log likelihood added to the model's anchor logits before the anchor filter. Unlike the
photometric match (photometric.py), which must drop the shading's unknown offset, this keeps the depth's
absolute scale, which tells a wide bronchus far away from a narrow one near. Matched against priors with
view sets (`gabl prior build --views 9`), whose anchors include tilted views, it carries most of the
position where the depth is exact (docs/model.md, "The depth match", which also says how far the depth
network's own depth gets).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..model.depth_conf import encode_depth
from .photometric import anchor_spectra, polar_sampler, ring_correlation, ring_radii, roll_of_shift, sample_polar


@dataclass(frozen=True)
class DepthMatchConfig:
    """Numbers of the depth match (docs/model.md, "The depth match"). tau 0 turns it off."""
    tau: float = 3.0             # score = -d2 / tau: the likelihood's temperature (chosen with the shipped
                                 # network on val2 and val3: docs/results/selection_val2.md, "Twentieth session")
    roll: bool = False           # the detected rotation: the selected anchor's, turned by this match's roll
                                 # (False: the photometric match's, as before)
    views_only: bool = True      # run only on priors with view sets (`gabl prior build --views`), where it was
                                 # measured to help (docs/model.md, "The depth match")
    rings: int = 12              # polar rings from 2 px to the edge of the depth map
    angles: int = 64             # samples per ring: the roll resolution is 360 / angles degrees
    offset_invariance: float = 0.0  # lam in [0, 1]: the share of the maps' mean offset that d2 leaves out
    no_hit_mm: float = 200.0     # a ray that hits nothing counts as this far (beyond the airway's far end)
    depth_scale_mm: float = 10.0  # log(1 + d / scale), as the depth encoder sees depth
    chunk: int = 64              # frames per batch in `distances` (memory: chunk x K x angles)

    def __post_init__(self):
        if not (np.isfinite(self.tau) and self.tau >= 0):
            raise ValueError(f"DepthMatchConfig.tau must be a finite number >= 0, got {self.tau}")
        if not 0.0 <= self.offset_invariance <= 1.0:
            raise ValueError(f"DepthMatchConfig.offset_invariance must be in [0, 1], got {self.offset_invariance}")
        if self.rings < 1 or self.angles < 4 or self.chunk < 1:
            raise ValueError(f"DepthMatchConfig needs rings >= 1, angles >= 4, chunk >= 1; got "
                             f"{self.rings}, {self.angles}, {self.chunk}")
        if not (self.no_hit_mm > 0 and self.depth_scale_mm > 0):
            raise ValueError(f"DepthMatchConfig.no_hit_mm and depth_scale_mm must be > 0, got {self.no_hit_mm}, "
                             f"{self.depth_scale_mm}")


class DepthMatch:
    """Per patient: the anchors' ring descriptors, once. Per frame: `scores(depth)`. Stateless."""

    def __init__(self, anchor_depths: np.ndarray, intrinsics: Intrinsics, conf: DepthMatchConfig = DepthMatchConfig()):
        """anchor_depths: [K, h, w] mm (0: no hit), at intrinsics (the prior bundle's depth camera)."""
        self.conf = conf
        self.intrinsics = intrinsics
        self._sampler = polar_sampler(intrinsics, ring_radii(intrinsics, conf.rings), conf.angles)
        A = self.descriptor(anchor_depths)                        # [K, R, M]
        self._FA = anchor_spectra(A).astype(np.complex64)
        self._a2 = (A.astype(np.float64) ** 2).sum((1, 2))        # [K]
        self._am = A.astype(np.float64).mean((1, 2))              # [K]

    def descriptor(self, depth: np.ndarray) -> np.ndarray:
        """depth: [N, h, w] mm at the match's intrinsics (0, inf or NaN: no hit) -> [N, rings, angles]."""
        return self.descriptor_log(encode_depth(depth, self.conf.depth_scale_mm, self.conf.no_hit_mm))

    def descriptor_log(self, log_depth: np.ndarray) -> np.ndarray:
        """log_depth: [N, h, w] log(1 + d / scale) (the depth network's output), clipped to [0, that of
        no_hit_mm] (NaN: no hit) -> [N, rings, angles]."""
        x = np.asarray(log_depth, np.float32)
        h, w = self.intrinsics.height, self.intrinsics.width
        if x.ndim != 3 or x.shape[1:] != (h, w):
            raise ValueError(f"DepthMatch takes [N, {h}, {w}] depth maps (its intrinsics'), got {list(x.shape)}")
        top = np.float32(np.log1p(self.conf.no_hit_mm / self.conf.depth_scale_mm))
        x = np.clip(np.where(np.isnan(x), top, x), 0.0, top)
        return sample_polar(x, self._sampler, self.conf.angles)

    def distances(self, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """depth: [N, h, w] mm -> (d2 [N, K] >= 0 at the best roll, roll [N, K] rad: the camera is anchor k
        turned by this about its optical axis)."""
        return self._distances(self.descriptor(depth))

    def distances_log(self, log_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """log_depth: [N, h, w] the depth network's output -> distances' (d2 [N, K], roll [N, K])."""
        return self._distances(self.descriptor_log(log_depth))

    def _distances(self, Q_all: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d2, roll = [], []
        for s in range(0, len(Q_all), self.conf.chunk):
            Q = Q_all[s:s + self.conf.chunk]
            corr = ring_correlation(Q, self._FA, self.conf.angles)               # [n, K, M], every roll
            m = corr.argmax(-1)                                                  # [n, K]
            best = np.take_along_axis(corr, m[..., None], -1)[..., 0]
            q2 = (Q.astype(np.float64) ** 2).sum((1, 2))[:, None]
            d = q2 + self._a2[None] - 2 * best
            if self.conf.offset_invariance:   # sum((x - y) - mean)^2 = sum(x - y)^2 - n mean^2 >= 0 for lam <= 1
                off = Q.astype(np.float64).mean((1, 2))[:, None] - self._am[None]
                d -= self.conf.offset_invariance * Q[0].size * off ** 2
            d2.append(np.maximum(d, 0.0)), roll.append(roll_of_shift(m, self.conf.angles))
        return np.concatenate(d2), np.concatenate(roll)

    def scores(self, log_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """log_depth: [h, w] the depth network's output for one frame, log(1 + d / scale) -> (score [K] =
        -d2 / tau, the log likelihood added to the logits; roll [K] rad)."""
        if self.conf.tau <= 0:
            raise ValueError("DepthMatch.scores needs tau > 0 (tau 0 means the match is off: do not run it)")
        d2, roll = self.distances_log(np.asarray(log_depth)[None])
        return -d2[0] / self.conf.tau, roll[0]
