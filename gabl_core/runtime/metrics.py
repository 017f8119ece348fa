"""Localization metrics (paper, sec. 4.1), per frame and summarised; no alignment (poses are in CT mm).

translation error ||t_est - t_gt|| (mm); rotation error the geodesic angle (deg); ATE_trans and
ATE_rot their means; SR-5 / SR-10 the share of frames (%) with translation error under 5 / 10 mm;
branch accuracy the share of frames (%) whose nearest centerline branch is the true branch.
Not in the paper: axis_err, the mean angle (deg) between the estimated and true optical axes (camera z),
which tells where the scope looks apart from its roll about that axis.
"""
from __future__ import annotations

import numpy as np

from ..airway.tree import CenterlineTree
from ..geometry import rotation_angle_deg

SUCCESS_MM = (5.0, 10.0)


def translation_errors(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """T_est, T_gt: [N, 4, 4] -> [N] mm."""
    return np.linalg.norm(T_est[..., :3, 3] - T_gt[..., :3, 3], axis=-1)


def rotation_errors(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """T_est, T_gt: [N, 4, 4] -> [N] geodesic degrees."""
    return rotation_angle_deg(T_est[..., :3, :3], T_gt[..., :3, :3])


def axis_errors(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """T_est, T_gt: [N, 4, 4] -> [N] degrees between the optical axes (camera z, REP-103)."""
    u, v = T_est[..., :3, 2], T_gt[..., :3, 2]
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1)))   # exact near 0


def branch_hits(T_est: np.ndarray, tree: CenterlineTree, branch_gt: np.ndarray) -> np.ndarray:
    """[N] bool: the nearest centerline branch of each estimated camera centre equals branch_gt [N]."""
    return tree.nearest_branch(T_est[..., :3, 3].reshape(-1, 3)) == np.asarray(branch_gt).reshape(-1)


def summarize(T_est: np.ndarray, T_gt: np.ndarray, tree: CenterlineTree | None = None,
              branch_gt: np.ndarray | None = None) -> dict[str, float]:
    """T_est, T_gt: [N, 4, 4]; branch_gt: [N] true branch ids (default: the nearest branch of the
    true camera centre) -> {"frames", "ATE_trans", "ATE_rot", "axis_err", "SR-5", "SR-10", "branch_acc"}
    (mm, deg, %; branch_acc only with a tree)."""
    T_est, T_gt = np.asarray(T_est, float), np.asarray(T_gt, float)
    if T_est.shape != T_gt.shape or T_est.ndim != 3 or T_est.shape[1:] != (4, 4) or len(T_est) == 0:
        raise ValueError(f"summarize: need two [N, 4, 4] pose arrays with N > 0, got {T_est.shape} and {T_gt.shape}")
    te, re = translation_errors(T_est, T_gt), rotation_errors(T_est, T_gt)
    out = {"frames": int(len(te)), "ATE_trans": float(te.mean()), "ATE_rot": float(re.mean()),
           "axis_err": float(axis_errors(T_est, T_gt).mean())}
    for mm in SUCCESS_MM:
        out[f"SR-{mm:g}"] = 100.0 * float((te < mm).mean())
    if tree is not None:
        if branch_gt is None:
            branch_gt = tree.nearest_branch(T_gt[:, :3, 3])
        out["branch_acc"] = 100.0 * float(branch_hits(T_est, tree, branch_gt).mean())
    return out
