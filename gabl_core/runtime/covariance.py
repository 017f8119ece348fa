"""What the published covariance holds: the heads' predicted variances, the anchor belief's spread, and
two calibration scales (docs/model.md, "The published covariance").

The Localizer builds a detected frame's covariance from the fine head's log variance plus, with `spread`,
the anchor filter's spread about the detected position (anchor_filter.AnchorFilter.spread); a tracked
frame's is the previous frame's (unscaled) plus the tracker's. `translation_scale` multiplies the
translation block of what is published, and only that: the variances are overconfident, and c = 2 is the
best single scale for the wall-aligned output on the validation airways (val3 + val4 and val2; c = 8 for the
paper's fused pose before the alignment: docs/results/selection_val2.md, "Seventeenth session" and the
twenty-ninth session's third rule). `rotation_scale` does the same for the rotation block (sqrt 2; 4 before).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ModelError


@dataclass(frozen=True)
class CovarianceConfig:
    """Numbers of the published covariance, chosen on val2 (docs/results/selection_val2.md)."""
    spread: bool = True              # add the anchor belief's spread about the detected position (needs the filter)
    translation_scale: float = 2.0   # x the translation block: the best single scale of the pooled NLL over val3 +
                                     # val4 and val2 with the wall alignment (11.84 nats at 8, the scale before it,
                                     # 10.76 at 2; docs/results/rule29c_covariance.txt)
    rotation_scale: float = 1.414    # x the rotation block: likewise, for the rotation error (sqrt 2: 4.17 nats at
                                     # 4, 3.53 at sqrt 2)

    def __post_init__(self):
        for name in ("translation_scale", "rotation_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"CovarianceConfig.{name} must be a finite number > 0, got {v}")


def covariance_from_logvar(logvar: np.ndarray, scale_mm: float) -> np.ndarray:
    """[6, 6] diagonal covariance from a head's log-variance: [1] over its 9-d pose vector, or [2] for
    its translation and rotation apart (ModelConf.logvar_parts).

    The loss (losses.uncertainty_mse) makes exp(logvar) the expected squared error summed over the part's
    numbers. Per axis, with the same variance sigma^2 on each: 3 sigma^2 for the translation (in units of
    scale_mm -> sigma^2 scale^2 mm^2 per axis) and 4 sigma^2 for a small rotation (rotation w moves the two
    6D columns by |w|^2 + w_z^2, so sigma^2 rad^2 per axis); with one log variance, 7 sigma^2 for both.
    """
    lv = np.asarray(logvar, np.float64).reshape(-1)
    if len(lv) not in (1, 2):
        raise ModelError(f"a pose head returned {len(lv)} log variances; the contract has 1 or 2",
                         "re-export the model with this version's `gabl export`")
    e = np.exp(np.clip(lv, -30.0, 30.0))
    var_t, var_r = (e[0] / 7.0, e[0] / 7.0) if len(e) == 1 else (e[0] / 3.0, e[1] / 4.0)
    return np.diag([var_t * scale_mm ** 2] * 3 + [var_r] * 3)


def scale_blocks(cov: np.ndarray, translation: float, rotation: float) -> np.ndarray:
    """cov: [6, 6] (x y z rx ry rz) -> a copy with the translation block [3, 3] multiplied by `translation`,
    the rotation block by `rotation`, and their cross terms by sqrt of both: D C D with
    D = diag(sqrt(translation) x 3, sqrt(rotation) x 3), positive definite as C is."""
    out = np.array(cov, np.float64)
    out[:3, :3] *= translation
    out[3:, 3:] *= rotation
    out[:3, 3:] *= np.sqrt(translation * rotation)
    out[3:, :3] *= np.sqrt(translation * rotation)
    return out
