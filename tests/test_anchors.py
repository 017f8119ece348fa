"""Anchors: FPS spacing, the anchor tree, look-at poses (on a hand-built Y airway, see conftest)."""
from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from scipy.spatial.distance import cdist, pdist

from gabl_core.errors import AirwayError
from gabl_core.geometry import look_at
from gabl_core.prior.anchors import (AnchorConf, anchor_poses, anchor_tree, distance_to_tip, farthest_point_sampling,
                                     make_anchors)


def _coverage(points, idx):
    return cdist(points, points[idx]).min(axis=1).max()


def test_fps_spacing_beats_random(y_airway):
    _, tree = y_airway
    k = 32
    idx = farthest_point_sampling(tree.points, k, seed=0, start=tree.root)
    assert idx[0] == tree.root and len(set(idx.tolist())) == k
    d_fps = pdist(tree.points[idx]).min()
    rng = np.random.default_rng(0)
    for _ in range(20):
        rand = rng.choice(len(tree.points), k, replace=False)
        assert d_fps >= pdist(tree.points[rand]).min()
        assert _coverage(tree.points, idx) <= _coverage(tree.points, rand)
    # Greedy FPS: the coverage radius is at most the smallest spacing (the 2-approximation bound).
    assert _coverage(tree.points, idx) <= d_fps + 1e-9
    np.testing.assert_array_equal(idx, farthest_point_sampling(tree.points, k, seed=5, start=tree.root))


def test_fps_too_many_points_is_a_clear_error(y_airway):
    _, tree = y_airway
    with pytest.raises(AirwayError, match="--anchors"):
        farthest_point_sampling(tree.points, len(tree.points) + 1, seed=0)


def test_anchor_graph_is_a_tree_rooted_at_the_trachea(y_airway):
    _, tree = y_airway
    nodes = farthest_point_sampling(tree.points, 40, seed=0, start=tree.root)
    # Move the root anchor off the trachea root: the root anchor must be the most proximal one.
    nodes = nodes[1:]
    edges = anchor_tree(tree, nodes)
    K = len(nodes)
    assert edges.shape == (K - 1, 2)
    g = nx.DiGraph(edges.tolist())
    g.add_nodes_from(range(K))
    assert nx.is_arborescence(g)
    root_anchor = next(n for n, d in g.in_degree() if d == 0)
    cl = tree.digraph()
    depth = nx.shortest_path_length(cl, tree.root)
    assert depth[int(nodes[root_anchor])] == min(depth[int(n)] for n in nodes)
    anchored = set(nodes.tolist())
    for a, b in edges:
        na, nb = int(nodes[a]), int(nodes[b])
        assert nx.has_path(cl, na, nb), "the parent anchor lies proximal to its child"
        between = nx.shortest_path(cl, na, nb)[1:-1]
        assert not anchored.intersection(between), "the parent is the nearest anchor towards the root"


def test_look_at_poses_rep103(y_airway):
    _, tree = y_airway
    conf = AnchorConf(num_anchors=48, look_ahead_mm=3.0, seed=3)
    nodes, edges, poses, roll = make_anchors(tree, conf)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(poses[:, :3, 3], tree.points[nodes])
    assert np.all((roll >= 0) & (roll < 2 * np.pi)) and np.std(roll) > 1.0
    np.testing.assert_array_equal(roll, make_anchors(tree, conf)[3])
    assert not np.array_equal(roll, make_anchors(tree, AnchorConf(num_anchors=48, seed=4))[3])

    # Optical z points along the branch the anchor is on, distally; at the tips along the last tangent.
    trachea_dir = np.array([0.0, 0.0, -1.0])
    parent = tree.parent_of()
    for i, n in enumerate(nodes):
        z = R[i, :, 2]
        b = tree.node_branch[n]
        if b == 0 and tree.points[n, 2] > 40.0 + conf.look_ahead_mm:
            np.testing.assert_allclose(z, trachea_dir, atol=1e-9)
        elif b > 0:
            tip = tree.points[tree.branches[b].nodes[-1]]
            d = (tip - tree.points[tree.branches[b].nodes[0]])
            np.testing.assert_allclose(z, d / np.linalg.norm(d), atol=1e-9)
        if len(tree.edges[tree.edges[:, 0] == n]) == 0:  # a tip: the last tangent
            t = tree.points[n] - tree.points[parent[n]]
            assert z @ t / np.linalg.norm(t) > 0.999
    # The roll is the angle about z from the roll-0 look-at frame (x right, y down).
    R0 = look_at(poses[:, :3, 3], poses[:, :3, 3] + R[:, :, 2])[:, :3, :3]
    ang = np.arctan2(np.einsum("kj,kj->k", R[:, :, 0], R0[:, :, 1]), np.einsum("kj,kj->k", R[:, :, 0], R0[:, :, 0]))
    np.testing.assert_allclose(np.mod(ang, 2 * np.pi), roll, atol=1e-9)


def test_anchor_poses_at_tip_and_bifurcation(y_airway):
    _, tree = y_airway
    tips = tree.tips()
    carina = tree.branches[0].nodes[-1]
    poses, _ = anchor_poses(tree, np.array([tips[0], carina, tree.root]), None, seed=0)
    z = poses[:, :3, 2]
    assert np.all(np.isfinite(poses))
    t = tree.points[tips[0]] - tree.points[tree.parent_of()[tips[0]]]
    assert z[0] @ (t / np.linalg.norm(t)) > 0.999
    # The carina looks into one of its child bronchi, not back up the trachea.
    assert z[1] @ np.array([0.0, 0.0, -1.0]) > 0.5 and abs(z[1][0]) > 0.5
    np.testing.assert_allclose(z[2], [0.0, 0.0, -1.0], atol=1e-9)


def test_anchors_keep_clear_of_the_tips(y_airway):
    _, tree = y_airway
    d = distance_to_tip(tree)
    np.testing.assert_allclose(d[tree.root], 60.0 + np.hypot(30.0, 28.0), atol=1e-6)
    assert np.all(d[tree.tips()] == 0)
    nodes = make_anchors(tree, AnchorConf(num_anchors=64, tip_clearance_mm=2.0))[0]
    assert nodes[0] == tree.root and d[nodes].min() >= 2.0
    # FPS still reaches out to (near) the tips.
    assert np.sort(d[nodes])[:2].max() < 2.6


def test_reference_frames_drop_the_sampled_roll(y_airway):
    """The fine regressor's reference frames: same centre and optical axis as the anchors, a roll that does
    not depend on the sampled one, and invariant to the patient's CT frame (they move with the anatomy)."""
    from gabl_core.airway.canonical import canonical_from_ct
    from gabl_core.geometry import make_pose
    from gabl_core.prior.anchors import reference_poses
    from scipy.spatial.transform import Rotation
    _, tree = y_airway
    C = canonical_from_ct(tree)
    a = make_anchors(tree, AnchorConf(num_anchors=32, seed=1))[2]
    b = make_anchors(tree, AnchorConf(num_anchors=32, seed=2))[2]          # same anchors, other rolls
    ref_a, ref_b = reference_poses(a, C), reference_poses(b, C)
    assert not np.allclose(a, b) and np.allclose(ref_a, ref_b)
    np.testing.assert_allclose(ref_a[:, :3, 2:], a[:, :3, 2:], atol=1e-9)   # optical axis and centre kept
    assert np.allclose(np.swapaxes(ref_a[:, :3, :3], 1, 2) @ ref_a[:, :3, :3], np.eye(3), atol=1e-9)
    # the same airway in another CT frame: reference frames move with it
    M = make_pose(Rotation.from_euler("xyz", [20, -35, 80], degrees=True).as_matrix(), [5.0, -7.0, 30.0])
    ref_m = reference_poses(M[None] @ a, C @ np.linalg.inv(M))
    np.testing.assert_allclose(ref_m, M[None] @ ref_a, atol=1e-9)


def test_anchor_count_follows_the_tree_length(y_airway):
    """K = num_anchors, or more on a long tree (max_spacing_mm of centerline per anchor), within max_anchors."""
    from gabl_core.prior.anchors import anchor_count
    tree = y_airway[1]
    L = tree.total_length()
    assert anchor_count(tree, AnchorConf(num_anchors=16, max_spacing_mm=None)) == 16
    assert anchor_count(tree, AnchorConf(num_anchors=16, max_spacing_mm=2.0)) == int(np.ceil(L / 2.0))
    assert anchor_count(tree, AnchorConf(num_anchors=16, max_spacing_mm=2.0, max_anchors=20)) == 20
    assert anchor_count(tree, AnchorConf(num_anchors=4 * int(L), max_spacing_mm=2.0)) == 4 * int(L)   # never fewer
    nodes = make_anchors(tree, AnchorConf(num_anchors=16, max_spacing_mm=2.0))[0]
    assert len(nodes) == int(np.ceil(L / 2.0)) == len(set(nodes.tolist()))
    # denser than the centerline's nodes: every candidate node, once
    dense = make_anchors(tree, AnchorConf(num_anchors=16, max_spacing_mm=1e-3, tip_clearance_mm=0.0))[0]
    assert len(dense) == len(tree.points) == len(set(dense.tolist()))
