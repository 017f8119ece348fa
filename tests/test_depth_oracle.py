"""The depth-oracle reference (`gabl evaluate --oracle`): real rendering of the Y airway of conftest."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from gabl_core.prior.build import render_depths
from gabl_core.runtime.metrics import rotation_errors
from gabl_core.runtime.depth_match import DepthMatch, DepthMatchConfig
from training.depth_oracle import oracle_poses, retrieve


def _asymmetric(bundle, n: int) -> list[int]:
    """The n anchors whose views vary most around the optical axis (in a straight tube every roll looks alike)."""
    spread = DepthMatch(bundle.anchor_depths, bundle.intrinsics).descriptor(bundle.anchor_depths).std(-1).mean(-1)
    return [int(k) for k in np.argsort(-spread)[:n]]


def _rolled(T: np.ndarray, deg: float) -> np.ndarray:
    T = T.copy()
    T[:3, :3] = T[:3, :3] @ Rotation.from_euler("z", deg, degrees=True).as_matrix()
    return T


def test_an_anchor_view_turned_by_a_roll_is_retrieved_with_that_roll(y_prior):
    mesh, bundle = y_prior
    picks, rolls = _asymmetric(bundle, 4), [0.0, 45.0, -100.0, 170.0]
    T_true = np.stack([_rolled(bundle.anchor_poses[k], r) for k, r in zip(picks, rolls)])
    depth = render_depths(mesh, T_true, bundle.intrinsics, progress=False)
    k, roll = retrieve(depth, bundle)
    assert list(k) == picks
    T = oracle_poses(depth, bundle)
    # the roll is found to within the descriptor's resolution (360 / 64 = 5.6 degrees), or half a turn off
    # where the view is two-fold symmetric (a Y bifurcation's two equal daughters)
    err, res = rotation_errors(T, T_true), 360 / DepthMatchConfig().angles
    assert np.all(np.minimum(err, 180 - err) <= res) and np.sum(err <= res) >= 3, err
    # without the roll the pose would be off by the roll itself: the test sees the sign
    assert rotation_errors(bundle.anchor_poses[picks], T_true)[1:].min() > 40


def test_the_descriptor_turns_with_the_image(y_prior):
    """A camera roll is a circular shift of the polar descriptor; the ring values do not change."""
    mesh, bundle = y_prior
    T = bundle.anchor_poses[_asymmetric(bundle, 1)[0]]
    M = DepthMatchConfig().angles
    d0, d1 = render_depths(mesh, np.stack([T, _rolled(T, 360 / M * 8)]), bundle.intrinsics, progress=False)
    a, b = DepthMatch(bundle.anchor_depths, bundle.intrinsics).descriptor(np.stack([d0, d1]))
    err = [np.abs(np.roll(b, s, axis=-1) - a).mean() for s in range(M)]
    assert int(np.argmin(err)) in (M - 8, 8) and min(err) < 0.1 * np.median(err)
