"""SE(3) helpers. A pose is a 4x4 float64 matrix T_a_b (frame b expressed in frame a), in mm.

Camera frames are optical (REP-103): z forward, x right, y down. Rotations go through
scipy's Rotation at the edges; inside the network the continuous 6D form is used.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R: [..., 3, 3], t: [..., 3] -> T: [..., 4, 4]."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms T: [..., 4, 4]."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def look_at(eye: np.ndarray, target: np.ndarray, roll: float | np.ndarray = 0.0,
            up_hint: np.ndarray | None = None) -> np.ndarray:
    """Camera pose T_world_cam at `eye` whose optical z axis points at `target`.

    eye, target: [..., 3]; roll: [...] radians about the optical axis.
    With roll 0 the camera's y (down) axis is as close as possible to -up_hint
    (default +z of the world, then +y where the view is vertical).
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    z = target - eye
    n = np.linalg.norm(z, axis=-1, keepdims=True)
    if np.any(n < 1e-9):
        raise ValueError("look_at: eye and target coincide")
    z = z / n
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]) if up_hint is None else up_hint, z.shape).copy()
    # Fall back to another up where the view is (nearly) parallel to it.
    par = np.abs(np.sum(up * z, axis=-1)) > 0.99
    up[par] = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)  # right = forward x up (y down = -up)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    R0 = np.stack([x, y, z], axis=-1)
    roll = np.broadcast_to(np.asarray(roll, dtype=np.float64), z.shape[:-1])
    Rz = Rotation.from_euler("z", roll.reshape(-1, 1)).as_matrix().reshape(roll.shape + (3, 3))
    return make_pose(R0 @ Rz, eye)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations R_a, R_b: [..., 3, 3] -> [...] degrees."""
    R = np.swapaxes(R_a, -1, -2) @ R_b
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """R: [..., 3, 3] -> [..., 6], the first two columns (Zhou et al. 2019)."""
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """[..., 6] -> R: [..., 3, 3] by Gram-Schmidt."""
    a, b = r6[..., :3], r6[..., 3:]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def rotation_from_offset6d(r6: np.ndarray) -> np.ndarray:
    """[..., 6] regressed 6D offset (a, b) -> R: [..., 3, 3], the rotation nearest (Frobenius) to [a, b, c].

    A regressor trained by MSE on the 6D form outputs the expected first two columns of R. Where it
    cannot tell the roll about the optical axis, both shrink towards 0, and Gram-Schmidt turns what is
    left into an arbitrary rotation, optical axis included. The third column, which the network does not
    output, is c = a x b, trusted in proportion to its length and topped up towards e_z by what it has lost
    (1 - |a x b|): a prior, since the offsets are relative to a frame that already looks along the view
    (the anchor's reference frame, or the previous camera). So an exact (orthonormal) prediction decodes
    exactly, as with Gram-Schmidt; a shrunken one keeps the frame's optical axis, and the tilt a partly
    shrunk one carries is pulled towards it (docs/model.md, "Decoding the offsets")."""
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., :3], r6[..., 3:]
    c = np.cross(a, b)
    c = c + (1.0 - np.minimum(np.linalg.norm(c, axis=-1, keepdims=True), 1.0)) * np.array([0.0, 0.0, 1.0])
    U, _, Vt = np.linalg.svd(np.stack([a, b, c], -1))
    D = np.ones(a.shape)
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))   # a rotation, not a reflection
    return (U * D[..., None, :]) @ Vt


def pose_to_quat_xyzw(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T: [..., 4, 4] -> (t [..., 3], q [..., 4] xyzw with w >= 0)."""
    q = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(T.shape[:-2] + (4,))
    q = np.where(q[..., 3:4] < 0, -q, q)
    return T[..., :3, 3].copy(), q


def pose_from_quat_xyzw(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    R = Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))
    return make_pose(R, t)
