"""A model-free second opinion on the anchor: the frame's shading against each anchor's depth map.

Not in the paper. The bronchoscope lights the airway from its tip, so a surface at depth d appears with
intensity ~ albedo * cos / d^2, and

    -0.5 log(intensity) = log d + c          (c: albedo, gain, exposure: unknown)

is log depth up to an offset. Sampled on polar rings around the principal point and made zero-mean and
unit-norm, it is compared with every anchor's log depth map on the same rays by normalised
cross-correlation, at every roll at once (FFT over the ring angle); the best roll's NCC is the anchor's
score. The Localizer adds `weight * NCC` to the model's anchor logits before the anchor filter, and
(`roll`) turns the selected anchor by its best roll for the detected rotation.

Alone it places the scope badly (about 52 mm on the val2 airways: without the unknown offset c, a wide
bronchus far away looks like a narrow one near), but it errs where the model does not: with the model's
logits it took 2.7 mm and 3.7 points of SR-10 off the filtered anchor there (docs/model.md,
"The photometric match"; rule and figures in docs/results/selection_val2.md). Cost per frame: one sparse
product (the ring sampler) and one [angles/2 + 1, rings, K] complex product, about 1 ms for 512 anchors.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import csr_matrix

from ..camera import Intrinsics


@dataclass(frozen=True)
class PhotometricConfig:
    """Numbers of the match (docs/model.md, "The photometric match"). weight 0 turns it off (score and roll)."""
    weight: float = 2.0          # logits += weight * NCC (NCC in [-1, 1]; chosen on val2 from 1, 2, 3, 5, 8)
    roll: bool = True            # the detected rotation: the selected anchor's, turned by the match's roll
    rings: int = 10              # polar rings from 2 px of the depth map to radius_frac of its edge
    angles: int = 64             # samples per ring (roll resolution 360 / angles degrees)
    radius_frac: float = 0.92    # stay inside the circular field of view (camera.FOV_RADIUS 0.98)
    min_intensity: float = 1.0   # floor for log (8-bit units): black pixels are far, not infinitely far
    blur_px: float = 0.0         # Gaussian blur (sigma, depth-map pixels) of the frame before the log (0: none)
    no_hit_mm: float = 200.0     # an anchor ray that hits nothing counts as this far (depth_oracle's)

    def __post_init__(self):
        if not (np.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"PhotometricConfig.weight must be a finite number >= 0, got {self.weight}")
        if self.rings < 1 or self.angles < 4:
            raise ValueError(f"PhotometricConfig needs rings >= 1 and angles >= 4, got {self.rings}, {self.angles}")
        if not 0 < self.radius_frac <= 1:
            raise ValueError(f"PhotometricConfig.radius_frac must be in (0, 1], got {self.radius_frac}")
        if not (np.isfinite(self.min_intensity) and self.min_intensity > 0):
            raise ValueError(f"PhotometricConfig.min_intensity must be a finite number > 0, got {self.min_intensity}")
        if not (np.isfinite(self.no_hit_mm) and self.no_hit_mm > 0):
            raise ValueError(f"PhotometricConfig.no_hit_mm must be a finite number > 0, got {self.no_hit_mm}")
        if not (np.isfinite(self.blur_px) and self.blur_px >= 0):
            raise ValueError(f"PhotometricConfig.blur_px must be a finite number >= 0, got {self.blur_px}")


def ring_radii(intr: Intrinsics, rings: int, radius_frac: float = 1.0) -> np.ndarray:
    """[rings] radii (px) from 2 px to radius_frac of the largest circle around the principal point."""
    r_max = min(intr.cx, intr.cy, intr.width - 1 - intr.cx, intr.height - 1 - intr.cy)
    return np.linspace(2.0, radius_frac * r_max, rings)


def polar_sampler(intr: Intrinsics, radii_px: np.ndarray, angles: int) -> csr_matrix:
    """[R * A, h * w] sparse bilinear interpolation onto rings of radii_px [R] (pixels at intr.fx) around
    the principal point, angle 0 along +x, growing towards +y (clockwise on screen); positions outside the
    image take the nearest pixel. A matrix: a frame costs one sparse product, not an interpolation call."""
    a = np.linspace(0.0, 2 * np.pi, angles, endpoint=False)
    r = np.asarray(radii_px, np.float64)[:, None]
    h, w = intr.height, intr.width
    y = np.clip(intr.cy + r * (intr.fy / intr.fx) * np.sin(a)[None], 0, h - 1).ravel()
    x = np.clip(intr.cx + r * np.cos(a)[None], 0, w - 1).ravel()
    y0, x0 = np.minimum(np.floor(y), h - 2).astype(int), np.minimum(np.floor(x), w - 2).astype(int)
    fy, fx = y - y0, x - x0
    rows = np.repeat(np.arange(len(y)), 4)
    cols = np.stack([y0 * w + x0, y0 * w + x0 + 1, (y0 + 1) * w + x0, (y0 + 1) * w + x0 + 1], 1).ravel()
    vals = np.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], 1).ravel()
    return csr_matrix((vals, (rows, cols)), shape=(len(y), h * w))


def sample_polar(images: np.ndarray, sampler: csr_matrix, angles: int) -> np.ndarray:
    """images: [N, h, w]; sampler: polar_sampler's -> [N, R, A] float32."""
    x = np.asarray(images, np.float64).reshape(len(images), -1)
    return (sampler @ x.T).T.reshape(len(images), -1, angles).astype(np.float32)


def _normalise(d: np.ndarray, flat: float = 1e-6) -> np.ndarray:
    """Zero mean, unit norm over the last two axes; a (near-)constant descriptor (a blank frame) -> zeros."""
    d = np.asarray(d, np.float64)
    d = d - d.mean(axis=(-2, -1), keepdims=True)
    n = np.linalg.norm(d, axis=(-2, -1), keepdims=True)
    return np.where(n > flat * np.sqrt(d.shape[-2] * d.shape[-1]), d / np.maximum(n, 1e-300), 0.0)


def anchor_spectra(A: np.ndarray) -> np.ndarray:
    """A: [K, R, M] ring descriptors -> [M/2 + 1, R, K] the conjugate spectra ring_correlation takes
    (frequency first, contiguous: the layout both of its products read fastest)."""
    return np.ascontiguousarray(np.conj(np.fft.rfft(A, axis=-1)).transpose(2, 1, 0))


def ring_correlation(Q: np.ndarray, FA: np.ndarray, angles: int) -> np.ndarray:
    """Q: [N, R, M] frame descriptors, FA: anchor_spectra [M/2 + 1, R, K] -> corr [N, K, M] with
    corr[q, k, m] = sum_r,a Q[q, r, a + m] A[k, r, a]: every roll of every anchor at once (FFT over the angle)."""
    FQ = np.fft.rfft(Q, axis=-1).transpose(2, 0, 1)                               # [F, N, R]
    if len(Q) == 1:
        # One frame (the runtime): a broadcast product summed over the rings. numpy's matmul hands this to the
        # BLAS thread pool, which spin-waits against onnxruntime's threads and any other busy process (on this
        # 2-core machine, 4,608 anchors: 2.4 ms this way, 260 ms by matmul while another job ran).
        F = (FQ[:, 0, :, None] * FA).sum(1)[:, None]                              # [F, 1, K]
    else:   # one [N, R] x [R, K] product per frequency (a batched matmul: no [N, K, R, F] array)
        F = np.matmul(FQ, FA)                                                     # [F, N, K]
    return np.fft.irfft(F.transpose(1, 2, 0), angles, axis=-1)


def roll_of_shift(m: np.ndarray, angles: int) -> np.ndarray:
    """Best shift m (bins) of ring_correlation -> the camera's roll (rad) relative to the anchor.
    Q(a + m) = A(a): the frame is the anchor's image turned by +m bins of image angle (y down, so clockwise
    on screen), which is the camera turned by -m bins about its optical axis (z forward)."""
    return -2 * np.pi * np.asarray(m) / angles


class PhotometricMatch:
    """Per patient: the anchors' descriptors, once. Per frame: `correlate(rgb)` (every roll) or `scores(rgb)`
    (the best). Stateless between frames."""

    def __init__(self, anchor_depths: np.ndarray, depth_intrinsics: Intrinsics, conf: PhotometricConfig = PhotometricConfig()):
        """anchor_depths: [K, h, w] mm (0: no hit) at depth_intrinsics (the prior bundle's)."""
        self.conf = conf
        self.depth_intrinsics = depth_intrinsics
        self.radii = ring_radii(depth_intrinsics, conf.rings, conf.radius_frac)
        d = np.asarray(anchor_depths, np.float32)
        log_d = np.log(np.where(np.isfinite(d) & (d > 0), d, conf.no_hit_mm))   # no hit (0, inf, NaN): far
        A = _normalise(sample_polar(log_d, polar_sampler(depth_intrinsics, self.radii, conf.angles), conf.angles))
        self._FA = anchor_spectra(A).astype(np.complex64)                          # [A/2+1, R, K]
        self._frame_sampler: tuple[Intrinsics, csr_matrix] | None = None           # for the last frame camera

    def descriptor(self, rgb: np.ndarray, intr: Intrinsics) -> np.ndarray:
        """rgb: [H, W, 3] uint8 at intrinsics intr -> [R, A]: pseudo log depth on the anchors' rays, zero
        mean and unit norm (all zeros for a frame without shading)."""
        gray = np.asarray(rgb, np.float32).mean(axis=2)
        h, w = self.depth_intrinsics.height, self.depth_intrinsics.width
        if gray.shape != (h, w):   # area-average to the depth maps' resolution first: no aliasing
            gray, intr = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA), intr.scaled(w, h)
        if self.conf.blur_px > 0:
            gray = cv2.GaussianBlur(gray, (0, 0), self.conf.blur_px)
        pseudo = -0.5 * np.log(np.maximum(gray, self.conf.min_intensity))
        if self._frame_sampler is None or self._frame_sampler[0] != intr:
            # The same rays as the anchors': radii in the depth maps' pixels, scaled by the focal lengths.
            radii = self.radii * intr.fx / self.depth_intrinsics.fx
            self._frame_sampler = intr, polar_sampler(intr, radii, self.conf.angles)
        return _normalise(sample_polar(pseudo[None], self._frame_sampler[1], self.conf.angles)[0])

    def correlate(self, rgb: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """rgb: [H, W, 3] uint8 (the model's input), intr: its intrinsics -> (the frame's descriptor [R, A],
        corr [K, A]: every anchor's correlation at every shift, ring_correlation's; all zeros for a frame
        without shading)."""
        Q = self.descriptor(rgb, intr)
        if not Q.any():
            return Q, np.zeros((self._FA.shape[-1], self.conf.angles))
        return Q, ring_correlation(Q[None].astype(np.float32), self._FA, self.conf.angles)[0]

    def scores(self, rgb: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """rgb: [H, W, 3] uint8 (the model's input), intr: its intrinsics -> (ncc [K] in [-1, 1], the best
        roll per anchor [K] rad: the camera is the anchor turned by this about its optical axis, z).
        A frame without shading (blank, covered lens) scores 0 everywhere, and its roll is NaN: unknown."""
        return best_roll(self.correlate(rgb, intr)[1])


def best_roll(corr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """corr: [K, A] (PhotometricMatch.correlate's) -> (the best NCC [K], its roll [K] rad; all NaN for a
    frame without shading, whose curves are all zeros; an anchor without relief in a shaded frame has roll 0)."""
    m = corr.argmax(axis=1)
    roll = roll_of_shift(m, corr.shape[1]) if corr.any() else np.full(len(m), np.nan)
    return corr[np.arange(len(m)), m].astype(np.float64), roll
