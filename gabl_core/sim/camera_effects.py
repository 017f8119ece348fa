"""What a real bronchoscope camera adds to a clean render: motion blur from the pose velocity,
vignetting, auto-gain (exposure normalisation), sensor noise, optional radial distortion, the
circular field-of-view mask, and JPEG artefacts. Stateful per video (auto-gain adapts over time).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import FOV_RADIUS, Intrinsics, fov_mask, fov_radius_map
from ..geometry import invert


@dataclass(frozen=True)
class EffectsConf:
    fov_radius: float = FOV_RADIUS     # circular mask radius, fraction of half the image size
    vignetting: float = 0.45           # brightness lost at the mask edge (cos^4-like falloff)
    target_mean: float = 0.30          # auto-gain drives the mean in-mask intensity here
    gain_adapt: float = 0.25           # auto-gain: per-frame step towards the target (1 = instant)
    max_gain: float = 4.0
    exposure_s: float = 1 / 60         # shutter time for motion blur
    max_blur_px: float = 12.0
    distortion_k1: float = 0.0         # optional radial distortion (normalised coords), 0 = off
    distortion_k2: float = 0.0
    jpeg: bool = True                  # JPEG artefacts


class CameraEffects:
    """Call per frame in order: effects(rgb, depth, T_prev, T_cur) -> rgb uint8 [H, W, 3]."""

    def __init__(self, intrinsics: Intrinsics, fps: float, gain: float, noise_std: float,
                 jpeg_quality: int, seed: int, conf: EffectsConf = EffectsConf()):
        self.K, self.fps, self.conf = intrinsics, fps, conf
        self.gain, self.noise_std, self.jpeg_quality = gain, noise_std, jpeg_quality
        self.rng = np.random.default_rng(seed)
        H, W = intrinsics.height, intrinsics.width
        self.mask = fov_mask(H, W, conf.fov_radius)
        self._mask_u8 = self.mask.astype(np.uint8)  # for cv2.mean and zeroing outside (faster than indexing)
        self._noise = np.empty((H, W * 3), np.float32)  # one channel: cv2 reads scalar std as (std, 0, 0, 0)
        r = fov_radius_map(H, W) / conf.fov_radius
        self.vignette = (1 - conf.vignetting * np.clip(r, 0, 1) ** 2.5)[..., None].astype(np.float32)
        self.auto_gain = None
        self.maps = self._distortion_maps() if (conf.distortion_k1 or conf.distortion_k2) else None

    def _distortion_maps(self) -> tuple[np.ndarray, np.ndarray]:
        K = self.K
        v, u = np.mgrid[:K.height, :K.width].astype(np.float32)
        x, y = (u - K.cx) / K.fx, (v - K.cy) / K.fy
        # Output pixel (distorted) samples the undistorted render: invert r_d = r (1 + k1 r^2 + k2 r^4)
        # by fixed-point iteration.
        xu, yu = x.copy(), y.copy()
        for _ in range(5):
            r2 = xu**2 + yu**2
            f = 1 + self.conf.distortion_k1 * r2 + self.conf.distortion_k2 * r2**2
            xu, yu = x / f, y / f
        return (xu * K.fx + K.cx).astype(np.float32), (yu * K.fy + K.cy).astype(np.float32)

    def _blur(self, img: np.ndarray, depth: np.ndarray, T_prev: np.ndarray, T_cur: np.ndarray) -> np.ndarray:
        """Linear motion blur along the image motion of the principal point over the exposure."""
        T_rel = invert(T_prev) @ T_cur  # current camera in the previous camera's frame
        valid = depth[depth > 0]
        z = float(np.median(valid)) if valid.size else 20.0
        p_cur = T_rel[:3, :3] @ np.array([0, 0, z]) + T_rel[:3, 3]  # a point ahead, seen from prev
        if p_cur[2] <= 1e-3:
            return img
        du = self.K.fx * p_cur[0] / p_cur[2]
        dv = self.K.fy * p_cur[1] / p_cur[2]
        scale = self.conf.exposure_s * self.fps
        length = float(np.hypot(du, dv)) * scale
        n = int(min(length, self.conf.max_blur_px))
        if n < 2:
            return img
        k = np.zeros((n | 1, n | 1), np.float32)
        c = (n | 1) // 2
        ang = np.arctan2(dv, du)
        cv2.line(k, (int(round(c - c * np.cos(ang))), int(round(c - c * np.sin(ang)))),
                 (int(round(c + c * np.cos(ang))), int(round(c + c * np.sin(ang)))), 1.0, 1)
        return cv2.filter2D(img, -1, k / max(k.sum(), 1e-6))

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, T_prev: np.ndarray | None,
                 T_cur: np.ndarray) -> np.ndarray:
        img = rgb.astype(np.float32) / 255.0
        if T_prev is not None:
            img = self._blur(img, depth, T_prev, T_cur)
        img *= self.vignette
        mean = float(np.mean(cv2.mean(img, mask=self._mask_u8)[:3])) + 1e-4
        want = float(np.clip(self.conf.target_mean / mean, 1 / self.conf.max_gain, self.conf.max_gain))
        self.auto_gain = want if self.auto_gain is None else \
            self.auto_gain * (want / self.auto_gain) ** self.conf.gain_adapt
        img *= self.auto_gain * self.gain
        # Poisson-Gaussian sensor noise (shot noise grows with the signal).
        sigma = self.noise_std * np.sqrt(0.25 + np.clip(img, 0, 1))
        # cv2.randn is 4x faster than numpy's normals; its generator is per thread, so it is seeded
        # from this video's rng on every frame (reproducible, independent of other videos).
        cv2.setRNGSeed(int(self.rng.integers(2**31)))
        img = img + sigma * cv2.randn(self._noise, 0.0, 1.0).reshape(img.shape)
        out = (np.clip(img, 0, 1) * 255).round().astype(np.uint8)
        if self.maps is not None:
            out = cv2.remap(out, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderValue=0)
        out *= self._mask_u8[..., None]
        if self.conf.jpeg:
            ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
        return out
