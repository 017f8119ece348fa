"""The paper's Inference Strategy: choose between the detected and the tracked pose per frame.

The detector (coarse anchor + fine regressor) is geometry-aware but jitters; the tracker (previous
output + predicted offset) is smooth but drifts. When the two disagree by more than an adaptive
threshold tau, the tracked pose is trusted (the detection is taken for a jump) and tau grows by a
fixed slope per consecutive tracking step, so that detection wins again before drift accumulates;
when they agree, the detected pose is output and tau is reset to its base value.
Shared by the ROS node and the offline evaluator (one implementation of the rule).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import rotation_angle_deg

DETECT = "detect"
TRACK = "track"


@dataclass(frozen=True)
class FusionConfig:
    """Numbers of the fusion rule (the paper gives none; these suit the airway scale).

    discrepancy = ||t_detect - t_track|| (mm) + rot_weight_mm_per_deg * angle(R_detect, R_track) (deg)
    """
    base_mm: float = 8.0                 # tau after a detection: a segmental bronchus is ~8-10 mm across
    slope_mm: float = 2.0                # tau grows by this per consecutive tracking step (back to detect in ~seconds)
    rot_weight_mm_per_deg: float = 0.1   # 10 deg of disagreement count like 1 mm

    def __post_init__(self):
        for name in ("base_mm", "slope_mm", "rot_weight_mm_per_deg"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"FusionConfig.{name} must be a finite number >= 0, got {getattr(self, name)}")


def discrepancy(T_a: np.ndarray, T_b: np.ndarray, rot_weight_mm_per_deg: float) -> float:
    """T_a, T_b: [4, 4] mm -> translation distance (mm) + weight * geodesic angle (deg)."""
    dt = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    return dt + rot_weight_mm_per_deg * float(rotation_angle_deg(T_a[:3, :3], T_b[:3, :3]))


class Fusion:
    """Stateful rule: `update` once per frame, `reset` at a new video (or a jump back in time)."""

    def __init__(self, conf: FusionConfig = FusionConfig()):
        self.conf = conf
        self.reset()

    def reset(self) -> None:
        self.threshold_mm = self.conf.base_mm
        self.started = False

    def update(self, T_detect: np.ndarray, T_track: np.ndarray | None) -> tuple[np.ndarray, str, float]:
        """T_detect, T_track: [4, 4] (T_track None or ignored on the first frame after a reset)
        -> (T_out [4, 4], mode "detect" | "track", the threshold tau (mm) this decision was made with)."""
        tau = self.threshold_mm
        if not self.started or T_track is None:
            self.started = True
            self.threshold_mm = self.conf.base_mm
            return T_detect, DETECT, tau
        if discrepancy(T_detect, T_track, self.conf.rot_weight_mm_per_deg) > tau:
            self.threshold_mm = tau + self.conf.slope_mm
            return T_track, TRACK, tau
        self.threshold_mm = self.conf.base_mm
        return T_detect, DETECT, tau
