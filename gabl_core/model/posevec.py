"""9-d pose vectors (numpy): translation / scale, then the 6D rotation (first two columns of R).

Used for the pose-encoder input (canonical pose, scale 100 mm) and for the regressed offsets
(fine: T_anchor^-1 @ T_cam, scale 10 mm; track: T_prev^-1 @ T_cam, scale 1 mm); see
docs/architecture.md.
"""
from __future__ import annotations

import numpy as np

from ..geometry import invert, make_pose, matrix_from_rot6d, rot6d_from_matrix, rotation_from_offset6d


def pose_vector(T: np.ndarray, scale_mm: float) -> np.ndarray:
    """T: [..., 4, 4] -> [..., 9] float32."""
    return np.concatenate([T[..., :3, 3] / scale_mm, rot6d_from_matrix(T[..., :3, :3])], -1).astype(np.float32)


def pose_from_vector(v: np.ndarray, scale_mm: float) -> np.ndarray:
    """[..., 9] -> T: [..., 4, 4] float64 (rotation by Gram-Schmidt)."""
    v = np.asarray(v, dtype=np.float64)
    return make_pose(matrix_from_rot6d(v[..., 3:]), v[..., :3] * scale_mm)


def pose_from_offset_vector(v: np.ndarray, scale_mm: float) -> np.ndarray:
    """A regressed offset [..., 9] -> T: [..., 4, 4] float64: the rotation by rotation_from_offset6d
    (nearest to the predicted columns with a prior on the optical axis, kept where the 6D output has shrunk)."""
    v = np.asarray(v, dtype=np.float64)
    return make_pose(rotation_from_offset6d(v[..., 3:]), v[..., :3] * scale_mm)


def relative_vector(T_ref: np.ndarray, T: np.ndarray, scale_mm: float) -> np.ndarray:
    """T_ref, T: [..., 4, 4] -> [..., 9] vector of T_ref^-1 @ T (T in T_ref's camera frame)."""
    return pose_vector(invert(T_ref) @ T, scale_mm)
