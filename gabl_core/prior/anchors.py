"""Anchors on the centerline: farthest point sampling, the anchor tree, and look-at poses.

The paper (sec. 3.1, 4): 512 anchors by farthest point sampling on the airway skeleton, a graph
that follows the bronchial tree's topology, and per anchor a camera at the anchor looking at its
adjacent node distally (two rotation angles from the local tangent) with a random roll.
"""
from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np
from scipy.spatial.transform import Rotation

from ..airway.tree import CenterlineTree
from ..errors import AirwayError
from ..geometry import look_at


@dataclass(frozen=True)
class AnchorConf:
    num_anchors: int = 512      # K, anchors per airway (paper: 512): the least; see max_spacing_mm
    max_spacing_mm: float | None = None  # None: exactly num_anchors. Else more anchors where the tree is long,
                                # at most this much centerline per anchor (the shipped model was trained at
                                # 2.06 mm on average; real CT trees at 512 have 2-8 mm; measured not to help,
                                # docs/model.md, "Anchor density")
    max_anchors: int = 4096     # bound on K from max_spacing_mm: the anchor encoder's adjacency is dense [K, K]
    look_ahead_mm: float = 3.0  # the camera looks at the centerline point this far distally (local tangent)
    min_ahead_mm: float = 1.0   # nearer a tip than this, look along the last tangent instead
    tip_clearance_mm: float = 1.0  # no anchor in a branch's last mm: extracted tips end ~0.1 mm from the wall
    seed: int = 0               # roll angles (and an FPS start where no root is given)
    # Not in the paper (off by default): extra view sets, rings of (tilt deg, views per ring). Each view
    # set repeats the K anchors with the optical axis tilted by `tilt` towards one azimuth, so that
    # anchors cover the views a steered scope takes, not the tangent alone (docs/model.md, "View sets").
    views: tuple[tuple[float, int], ...] = ()


def farthest_point_sampling(points: np.ndarray, k: int, seed: int = 0, start: int | None = None) -> np.ndarray:
    """Greedy farthest point sampling (Euclidean).

    points: [N, 3]; k <= N; start: the first index (the trachea root, for determinism; drawn
    from `seed` when None) -> idx: [k] int64, distinct, in sampling order.
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if not 0 < k <= n:
        raise AirwayError(f"cannot sample {k} anchors from a centerline of {n} nodes",
                          f"ask for at most {n} anchors (`gabl prior build --anchors {n}`; for "
                          "`gabl simulate`, build the prior so and pass it with --prior)")
    first = int(np.random.default_rng(seed).integers(n)) if start is None else int(start)
    idx = np.empty(k, dtype=np.int64)
    idx[0] = first
    dist = np.linalg.norm(points - points[first], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(dist))
        np.minimum(dist, np.linalg.norm(points - points[idx[i]], axis=1), out=dist)
    return idx


def _topological_parents(tree: CenterlineTree) -> tuple[list[int], np.ndarray]:
    """Nodes in breadth-first order from the root, and [N] parent node (-1 at the root)."""
    g = tree.digraph()
    if not nx.is_arborescence(g.subgraph(nx.descendants(g, tree.root) | {tree.root})):
        raise AirwayError("the centerline is not a tree rooted at the trachea",
                          "re-extract it with `gabl airway centerline`")
    order = [tree.root] + [v for _, v in nx.bfs_edges(g, tree.root)]
    return order, tree.parent_of()


def anchor_tree(tree: CenterlineTree, anchor_nodes: np.ndarray) -> np.ndarray:
    """The anchor graph, a tree that follows the bronchial tree.

    anchor_nodes: [K] centerline node per anchor -> edges: [K-1, 2] (parent, child) anchor indices.
    The parent of anchor b is the nearest anchor on the centerline path from b towards the root;
    anchors with none above them hang from the root anchor (the one nearest the trachea root).
    """
    anchor_nodes = np.asarray(anchor_nodes, dtype=np.int64)
    order, parent = _topological_parents(tree)
    anchor_of = np.full(len(tree.points), -1, dtype=np.int64)
    anchor_of[anchor_nodes] = np.arange(len(anchor_nodes))
    # above[v]: the nearest anchor at v or proximal to it (-1 if none); BFS order visits parents first.
    above = np.full(len(tree.points), -1, dtype=np.int64)
    for v in order:
        above[v] = anchor_of[v] if anchor_of[v] >= 0 else (above[parent[v]] if parent[v] >= 0 else -1)
    reached = above[anchor_nodes] >= 0
    if not reached.all():
        raise AirwayError(f"{int((~reached).sum())} anchors are not reachable from the trachea root",
                          "sample anchors on the centerline tree's nodes only")
    # Arc length from the root; the nearest anchor has no anchor above it.
    depth = np.zeros(len(tree.points))
    for v in order[1:]:
        depth[v] = depth[parent[v]] + np.linalg.norm(tree.points[v] - tree.points[parent[v]])
    root_anchor = int(np.argmin(depth[anchor_nodes]))
    edges = []
    for b, node in enumerate(anchor_nodes):
        if b == root_anchor:
            continue
        a = above[parent[node]] if parent[node] >= 0 else -1
        edges.append((root_anchor if a < 0 else int(a), b))
    return np.asarray(edges, dtype=np.int64).reshape(-1, 2)


def _walk(tree: CenterlineTree, node: int, dist_mm: float, children: dict[int, list[int]],
          parent: np.ndarray, listed: dict[int, set[int]], distal: bool) -> tuple[int, float]:
    """Walk from `node` along the tree (distally or proximally) until `dist_mm` of arc length.

    Distally, at a bifurcation the walk keeps to the anchor's own branch, else the child branch
    that lists the node, else the child that best continues the incoming tangent.
    -> (the node reached, the arc length walked).
    """
    branch = tree.node_branch[node]
    walked, cur = 0.0, node
    while walked < dist_mm:
        if distal:
            kids = children.get(cur, [])
            if not kids:
                break
            if len(kids) == 1:
                nxt = kids[0]
            else:
                same = [c for c in kids if tree.node_branch[c] == branch]
                owner = [c for c in kids if cur in listed.get(int(tree.node_branch[c]), ())]
                if same or owner:
                    nxt = (same or owner)[0]
                else:
                    back = parent[cur] if parent[cur] >= 0 else cur
                    t_in = tree.points[cur] - tree.points[back]
                    dirs = tree.points[kids] - tree.points[cur]
                    cos = dirs @ t_in / (np.linalg.norm(dirs, axis=1) * max(np.linalg.norm(t_in), 1e-9))
                    nxt = kids[int(np.argmax(cos))]
        else:
            if parent[cur] < 0:
                break
            nxt = int(parent[cur])
        walked += float(np.linalg.norm(tree.points[nxt] - tree.points[cur]))
        cur = int(nxt)
    return cur, walked


def anchor_poses(tree: CenterlineTree, anchor_nodes: np.ndarray, anchor_edges: np.ndarray | None = None,
                 seed: int = 0, conf: AnchorConf = AnchorConf()) -> tuple[np.ndarray, np.ndarray]:
    """Look-at camera poses at the anchors.

    anchor_nodes: [K] centerline nodes; anchor_edges: [K-1, 2] (unused: the viewing direction comes
    from the centerline itself, which is finer than the anchor graph; kept for the paper's signature)
    -> (poses [K, 4, 4] T_ct_cam with optical z towards the centerline `look_ahead_mm` distally,
    roll [K] radians, uniform in [0, 2pi) from `seed`).
    """
    del anchor_edges
    anchor_nodes = np.asarray(anchor_nodes, dtype=np.int64)
    parent = tree.parent_of()
    children: dict[int, list[int]] = {}
    for p, c in tree.edges.tolist():
        children.setdefault(p, []).append(c)
    listed = {b.id: set(b.nodes) for b in tree.branches}
    eye = tree.points[anchor_nodes].astype(np.float64)
    target = np.empty_like(eye)
    for i, node in enumerate(anchor_nodes.tolist()):
        ahead, walked = _walk(tree, node, conf.look_ahead_mm, children, parent, listed, distal=True)
        if walked >= conf.min_ahead_mm:
            target[i] = tree.points[ahead]
            continue
        # At (or next to) a tip: continue the last tangent, measured from proximal.
        behind, back = _walk(tree, ahead, conf.look_ahead_mm, children, parent, listed, distal=False)
        if back <= 0:
            raise AirwayError(f"anchor {i} lies on a centerline without length",
                              "check the centerline tree (it has a single node)")
        target[i] = eye[i] + (tree.points[ahead] - tree.points[behind])
    roll = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, len(anchor_nodes))
    return look_at(eye, target, roll), roll


def view_rotations(views: tuple[tuple[float, int], ...]) -> np.ndarray:
    """views: rings of (tilt deg, count) -> [V, 3, 3] camera-frame rotations, the identity first; ring r's
    azimuths are (j + (r mod 2) / 2) * 360 / count degrees, so neighbouring rings interleave."""
    out = [np.eye(3)]
    for r, (tilt, count) in enumerate(views):
        if not (0 < float(tilt) < 90) or int(count) < 1:
            raise AirwayError(f"view ring {(tilt, count)} is invalid",
                              "pass rings as TILTxCOUNT with 0 < TILT < 90 degrees and COUNT >= 1, e.g. 12x4,24x6")
        az = (np.arange(int(count)) + 0.5 * (r % 2)) * 2 * np.pi / int(count)
        axes = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1)
        out.extend(Rotation.from_rotvec(np.radians(float(tilt)) * axes).as_matrix())
    return np.stack(out)


def expand_views(anchor_poses: np.ndarray, anchor_edges: np.ndarray, views: tuple[tuple[float, int], ...]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """anchor_poses: [K, 4, 4]; anchor_edges: [K-1, 2] -> (poses [V K, 4, 4], edges [V (K-1), 2]):
    view set v is anchors v K .. v K + K-1, each anchor turned by view_rotations(views)[v] about its own
    centre, and its own copy of the anchor tree (the GCN sees each view set as the paper's anchor graph)."""
    K = len(anchor_poses)
    R = view_rotations(views)
    poses = np.repeat(np.asarray(anchor_poses, np.float64)[None], len(R), 0)        # [V, K, 4, 4]
    poses[:, :, :3, :3] = poses[:, :, :3, :3] @ R[:, None]
    edges = np.concatenate([np.asarray(anchor_edges, np.int64) + v * K for v in range(len(R))])
    return poses.reshape(-1, 4, 4), edges


def reference_poses(anchor_poses: np.ndarray, canonical_from_ct: np.ndarray) -> np.ndarray:
    """The anchors' roll-free reference frames, which the fine regressor's offsets are relative to.

    anchor_poses: [K, 4, 4] T_ct_cam; canonical_from_ct: [4, 4] -> [K, 4, 4] T_ct_ref: each anchor's centre
    and optical axis with the sampled roll replaced by an anatomical one: camera "up" as near as possible
    to the canonical airway frame's +y (the axis across the carina's plane), or its -z (towards the
    trachea) where the view runs within 8 degrees of that axis. The same in every patient (the canonical
    frame is anatomical, unlike CT axes) and independent of the random anchor roll, so the offset's roll
    and lateral translation mean the same thing in every airway (docs/model.md).
    """
    anchor_poses = np.asarray(anchor_poses, dtype=np.float64)
    R_can = np.asarray(canonical_from_ct, dtype=np.float64)[:3, :3]
    y_ct, up_z_ct = R_can.T @ np.array([0.0, 1.0, 0.0]), R_can.T @ np.array([0.0, 0.0, -1.0])
    eye, view = anchor_poses[:, :3, 3], anchor_poses[:, :3, 2]
    near_y = np.abs(view @ y_ct) > 0.99
    up = np.where(near_y[:, None], up_z_ct[None], y_ct[None])
    return look_at(eye, eye + view, 0.0, up_hint=up)


def fine_frames(anchor_poses: np.ndarray, canonical_from_ct: np.ndarray, fine_frame: str) -> np.ndarray:
    """[K, 4, 4] the frames the fine offsets are relative to: reference_poses for "reference", the anchor
    poses themselves for "anchor" (ModelConf.fine_frame; the ONNX metadata of the same name)."""
    if fine_frame == "reference":
        return reference_poses(anchor_poses, canonical_from_ct)
    if fine_frame == "anchor":
        return np.asarray(anchor_poses, dtype=np.float64)
    raise ValueError(f"fine_frame must be 'reference' or 'anchor', got '{fine_frame}'")


def distance_to_tip(tree: CenterlineTree) -> np.ndarray:
    """[N] arc length (mm) from each node distally to its nearest tip (0 at the tips)."""
    order, parent = _topological_parents(tree)
    dist = np.full(len(tree.points), np.inf)
    dist[tree.tips()] = 0.0
    for v in reversed(order[1:]):  # children before parents
        p = parent[v]
        dist[p] = min(dist[p], dist[v] + float(np.linalg.norm(tree.points[v] - tree.points[p])))
    return dist


def anchor_count(tree: CenterlineTree, conf: AnchorConf = AnchorConf()) -> int:
    """K: conf.num_anchors, or more where the tree is longer than num_anchors * max_spacing_mm
    (at most conf.max_anchors; never below num_anchors)."""
    k = conf.num_anchors
    if conf.max_spacing_mm:
        k = max(k, min(int(np.ceil(tree.total_length() / conf.max_spacing_mm)), conf.max_anchors))
    return k


def make_anchors(tree: CenterlineTree, conf: AnchorConf = AnchorConf()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """FPS from the trachea root over the nodes at least `tip_clearance_mm` from a tip, anchor tree,
    look-at poses.

    -> (anchor_nodes [K], anchor_edges [K-1, 2], poses [K, 4, 4], roll [K]).
    """
    k = anchor_count(tree, conf)
    cand = np.flatnonzero(distance_to_tip(tree) >= conf.tip_clearance_mm)
    if tree.root not in cand or len(cand) < k:
        cand = np.arange(len(tree.points))  # a tiny tree: every node
    if conf.num_anchors <= len(cand) < k:
        k = len(cand)                       # denser than the centerline's nodes: every candidate
    start = int(np.flatnonzero(cand == tree.root)[0])
    nodes = cand[farthest_point_sampling(tree.points[cand], k, conf.seed, start=start)]
    edges = anchor_tree(tree, nodes)
    poses, roll = anchor_poses(tree, nodes, edges, conf.seed, conf)
    return nodes, edges, poses, roll
