"""Pinhole intrinsics, in pixels, for an image of width x height."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, size: int, fov_deg: float = 80.0) -> "Intrinsics":
        if not 10.0 <= fov_deg <= 170.0:   # a pinhole camera: 0 is infinite focal length, 180 none
            from .errors import GablError
            raise GablError(f"--fov {fov_deg:g} degrees is out of range",
                            "pass a pinhole field of view between 10 and 170 degrees")
        f = 0.5 * size / np.tan(np.radians(fov_deg) / 2.0)
        return cls(size, size, f, f, (size - 1) / 2.0, (size - 1) / 2.0)

    @classmethod
    def snrlab(cls) -> "Intrinsics":
        """SNRLab's ex-vivo bronchoscope calibration (200x200)."""
        return cls(200, 200, 127.0, 127.0, 97.5, 101.6)

    def scaled(self, width: int, height: int | None = None) -> "Intrinsics":
        """The same camera resampled to width x height (pixel-centre convention)."""
        height = width if height is None else height
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy,
                          (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                   float(d["cx"]), float(d["cy"]))

    def close_to(self, other: "Intrinsics", rel: float = 1e-3) -> bool:
        a = np.array([self.fx, self.fy, self.cx, self.cy])
        b = np.array([other.fx, other.fy, other.cx, other.cy])
        return (self.width, self.height) == (other.width, other.height) and bool(
            np.all(np.abs(a - b) <= rel * np.maximum(1.0, np.abs(b))))

    def rays(self) -> np.ndarray:
        """Unit ray directions in the camera frame, [H, W, 3]."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u, float)], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


# The scope's image is a centred circle; the simulator masks it and the runtime crops to it.
FOV_RADIUS = 0.98   # mask radius, fraction of half the image size


def fov_radius_map(height: int, width: int) -> np.ndarray:
    """[H, W] float: each pixel's distance from the image centre, in units of half the image size."""
    v, u = np.ogrid[:height, :width]
    return np.hypot((u - (width - 1) / 2) / (width / 2), (v - (height - 1) / 2) / (height / 2))


def fov_mask(height: int, width: int, radius: float = FOV_RADIUS) -> np.ndarray:
    """[H, W] bool: the bronchoscope's circular field of view."""
    return fov_radius_map(height, width) <= radius
