"""A model-free reference: retrieve each frame's anchor from its *exact* depth map (`gabl evaluate --oracle`).

No network sees the airway better than the simulator's own depth map of the frame. Here it is compared
with every anchor's depth map (the prior's, as the anchor encoder sees them) by a roll-invariant
descriptor: log depth sampled on polar rings around the principal point; the best circular shift over
the angle is the best camera roll (gabl_core/runtime/depth_match.py, which the runtime's depth match shares). The estimate is the nearest anchor's pose, rolled by that shift.

What this scores bounds what a single frame's geometry tells a coarse classifier over these anchors
without learning, and so how much the temporal part of the model has to add (docs/model_card.md).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gabl_core.runtime.depth_match import DepthMatch, DepthMatchConfig


def retrieve(frame_depth: np.ndarray, bundle, conf: DepthMatchConfig = DepthMatchConfig()) -> tuple[np.ndarray, np.ndarray]:
    """frame_depth: [N, h, w] mm at the bundle's depth intrinsics; bundle: PriorBundle
    -> (anchor index [N], roll [N] rad: the camera is the anchor rotated by this about its optical axis)."""
    d2, roll = DepthMatch(bundle.anchor_depths, bundle.intrinsics, conf).distances(frame_depth)
    k = d2.argmin(1)
    return k, roll[np.arange(len(k)), k]


def oracle_poses(frame_depth: np.ndarray, bundle, conf: DepthMatchConfig = DepthMatchConfig()) -> np.ndarray:
    """frame_depth: [N, h, w] mm -> [N, 4, 4] T_ct_cam: the retrieved anchor's pose, rolled."""
    k, roll = retrieve(frame_depth, bundle, conf)
    T = bundle.anchor_poses[k].astype(np.float64).copy()
    T[:, :3, :3] = T[:, :3, :3] @ Rotation.from_rotvec(roll[:, None] * np.array([0.0, 0.0, 1.0])).as_matrix()
    return T
