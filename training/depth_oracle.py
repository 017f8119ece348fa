"""A model-free reference: retrieve each frame's anchor from its *exact* depth map (`gabl evaluate --oracle`).

No network sees the airway better than the simulator's own depth map of the frame. Here it is compared
with every anchor's depth map (the prior's, as the anchor encoder sees them) by a roll-invariant
descriptor: log depth sampled on polar rings around the principal point; the best circular shift over
the angle is the best camera roll. The estimate is the nearest anchor's pose, rolled by that shift.

What this scores bounds what a single frame's geometry tells a coarse classifier over these anchors
without learning, and so how much the temporal part of the model has to add (docs/model_card.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gabl_core.camera import Intrinsics
from gabl_core.runtime.photometric import (anchor_spectra, polar_sampler, ring_correlation, ring_radii, roll_of_shift,
                                           sample_polar)


@dataclass(frozen=True)
class OracleConf:
    rings: int = 12             # polar rings from 2 px to the edge of the depth map
    angles: int = 64            # samples per ring: the roll resolution is 360 / angles degrees
    no_hit_mm: float = 200.0    # a ray that hits nothing counts as this far (beyond the airway's far end)
    depth_scale_mm: float = 10.0   # log(1 + d / scale), as the depth encoder sees depth
    chunk: int = 64             # frames per batch (memory: chunk x K x angles complex numbers)


def polar_descriptor(depth: np.ndarray, cx: float, cy: float, conf: OracleConf = OracleConf()) -> np.ndarray:
    """depth: [N, h, w] mm (0 = no hit); (cx, cy): principal point in pixels -> [N, rings, angles].
    The rings of the runtime's photometric match (gabl_core/runtime/photometric.py), to the edge."""
    h, w = np.shape(depth)[1:]
    intr = Intrinsics(w, h, 1.0, 1.0, cx, cy)        # rings in pixels: only the principal point matters
    sampler = polar_sampler(intr, ring_radii(intr, conf.rings), conf.angles)
    return sample_polar(np.log1p(np.where(depth > 0, depth, conf.no_hit_mm) / conf.depth_scale_mm), sampler, conf.angles)


def retrieve(frame_depth: np.ndarray, bundle, conf: OracleConf = OracleConf()) -> tuple[np.ndarray, np.ndarray]:
    """frame_depth: [N, h, w] mm at the bundle's depth intrinsics; bundle: PriorBundle
    -> (anchor index [N], roll [N] rad: the camera is the anchor rotated by this about its optical axis)."""
    c = bundle.intrinsics
    A = polar_descriptor(bundle.anchor_depths, c.cx, c.cy, conf)             # [K, R, M]
    FA = anchor_spectra(A)
    a2 = (A ** 2).sum((1, 2))
    ks, shifts = [], []
    for s in range(0, len(frame_depth), conf.chunk):
        Q = polar_descriptor(frame_depth[s:s + conf.chunk], c.cx, c.cy, conf)  # [n, R, M]
        corr = ring_correlation(Q, FA, conf.angles)                           # [n, K, M], every roll
        best = corr.argmax(-1)                                                # [n, K]
        d2 = (Q ** 2).sum((1, 2))[:, None] + a2[None] - 2 * np.take_along_axis(corr, best[..., None], -1)[..., 0]
        k = d2.argmin(1)
        ks.append(k), shifts.append(best[np.arange(len(k)), k])
    k, m = np.concatenate(ks), np.concatenate(shifts)
    return k, roll_of_shift(m, conf.angles)


def oracle_poses(frame_depth: np.ndarray, bundle, conf: OracleConf = OracleConf()) -> np.ndarray:
    """frame_depth: [N, h, w] mm -> [N, 4, 4] T_ct_cam: the retrieved anchor's pose, rolled."""
    k, roll = retrieve(frame_depth, bundle, conf)
    T = bundle.anchor_poses[k].astype(np.float64).copy()
    T[:, :3, :3] = T[:, :3, :3] @ Rotation.from_rotvec(roll[:, None] * np.array([0.0, 0.0, 1.0])).as_matrix()
    return T
