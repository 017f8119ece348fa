"""Scope trajectories that move like a bronchoscopist's: in from the upper trachea to target
branches and back, with pauses, back-and-forth and occasional fast moves, the camera drifting
within the lumen, looking mostly along it, and twisting (roll).

A route is a walk on the centerline tree (node indices); the scope advances along it with a
random, smoothed speed profile. Poses are T_ct_cam in mm, REP-103 optical (z forward).
"""
from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter1d, minimum_filter1d
from scipy.spatial import cKDTree

from ..airway.tree import CenterlineTree
from ..errors import AirwayError
from ..geometry import look_at


@dataclass(frozen=True)
class TrajectoryConf:
    fps: float = 30.0
    speed_mm_s: tuple[float, float] = (3.0, 10.0)     # ordinary advance speed (min 2 mm/s at the slow end, smoothing)
    fast_mm_s: tuple[float, float] = (11.0, 15.0)     # occasional fast moves (max speed 15 mm/s)
    segment_s: tuple[float, float] = (0.6, 2.5)       # duration of one constant-speed stretch
    pause_s: tuple[float, float] = (0.4, 1.5)
    back_mm: tuple[float, float] = (3.0, 12.0)        # a back-and-forth pulls back this far
    p_pause: float = 0.15                             # probability of each kind of stretch
    p_back: float = 0.15
    p_fast: float = 0.15
    trachea_speedup: float = 2.0                      # bronchoscopists pass the trachea quickly (cap 15 mm/s)
    max_speed_mm_s: float = 15.0
    speed_smooth_s: float = 0.15                      # Gaussian sigma on the speed (acceleration)
    start_fraction: tuple[float, float] = (0.1, 0.3)  # start this far down the trachea
    # The recorded clip begins this many seconds into the procedure (uniform in [min, max]; (0, 0): at
    # the start, in the upper trachea). Short clips from the start stay in the trachea (97% of frames
    # for 8 s clips), so training data starts 0-60 s in.
    start_s: tuple[float, float] = (0.0, 0.0)
    min_lumen_radius_mm: float = 2.0                  # the scope does not enter thinner airways
    min_clearance_mm: float = 1.0                     # camera centre to the wall, always
    clearance_margin_mm: float = 0.5                  # kept on top, for the sampled-surface estimate
    drift_fraction: float = 0.5                       # lateral drift, fraction of the local radius
    drift_period_s: float = 2.5                       # smoothness of drift, tilt and roll rate
    tangent_window_mm: float = 6.0                    # view direction: tangent averaged over +-this
    tilt_std_deg: float = 10.0                        # view perturbation from the tangent
    max_tilt_deg: float = 30.0
    roll_rate_std_deg_s: float = 30.0                 # twisting the scope: smooth random roll rate
    surface_spacing_mm: float = 0.4                   # surface sample for the clearance estimate
    # A target (e.g. a nodule) usually lies outside the airway: the scope drives to the reachable
    # airway point nearest it. Farther than this from the airway wall, it is refused as unreachable
    # (med-mpd's nodule targets are 37-50 mm from their segmented airways).
    target_max_gap_mm: float = 60.0


@dataclass
class Trajectory:
    """poses: [N, 4, 4] T_ct_cam mm; route_s: [N] arc length along the route (mm);
    speed: [N] mm/s signed; clearance: [N] mm, camera centre to the wall (exact, positive inside)."""
    poses: np.ndarray
    route_s: np.ndarray
    speed: np.ndarray
    clearance: np.ndarray
    fps: float


class LumenClearance:
    """Distance from points to the airway wall. `estimate`: KD-tree on a dense surface sample
    (fast, over-estimates by at most about the sample spacing, blind to inside/outside). `exact`:
    signed point-triangle distance over the nearest triangles (positive inside the lumen, needs a
    watertight mesh with outward normals; trimesh.proximity.signed_distance costs ~75 ms a point
    on a 160k-face airway, this ~0.1 ms)."""

    def __init__(self, mesh: trimesh.Trimesh, spacing_mm: float = 0.4, seed: int = 0,
                 max_edge_mm: float = 2.0, candidates: int = 24):
        self.mesh = _refined(mesh, max_edge_mm)  # short triangles: their centroids find the nearest one
        n = int(np.clip(mesh.area / spacing_mm**2, 1000, 2_000_000))
        pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
        self.samples = np.vstack([pts, mesh.vertices])
        self.kd = cKDTree(self.samples)
        self.tri = self.mesh.triangles
        self.tri_kd = cKDTree(self.tri.mean(axis=1))
        self.normals = self.mesh.face_normals
        self.k = min(candidates, len(self.tri))

    def estimate(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """xyz: [M, 3] -> (distance [M] mm, nearest surface sample [M, 3])."""
        d, i = self.kd.query(xyz)
        return d, self.samples[i]

    def exact(self, xyz: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """xyz: [M, 3] -> signed distance [M] mm to the wall, positive inside the lumen."""
        xyz = np.atleast_2d(np.asarray(xyz, np.float64))
        out = np.empty(len(xyz))
        for a in range(0, len(xyz), chunk):
            x = xyz[a:a + chunk]
            cand = self.tri_kd.query(x, k=self.k)[1].reshape(len(x), -1)
            cp = trimesh.triangles.closest_point(self.tri[cand].reshape(-1, 3, 3),
                                                 np.repeat(x, cand.shape[1], axis=0)).reshape(len(x), -1, 3)
            d = np.linalg.norm(cp - x[:, None], axis=2)
            dmin = d.min(axis=1)
            # Sign from the pseudo-normal of the nearest triangles (ties at shared edges/vertices).
            near = d <= dmin[:, None] + 1e-6
            n = (self.normals[cand] * near[..., None]).sum(axis=1)
            j = d.argmin(axis=1)
            side = np.einsum("ij,ij->i", x - cp[np.arange(len(x)), j], n)
            out[a:a + chunk] = np.where(side <= 0, dmin, -dmin)
        return out


def keep_inside(eye: np.ndarray, centre: np.ndarray, clearance: "LumenClearance", need_mm: float,
                margin_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """eye, centre: [N, 3] camera positions and their centerline points -> (eye moved where it was less than
    need_mm inside the wall, its exact signed clearance [N]). A position still short after 10 steps restarts
    from its centerline point; the caller decides what a position short after 20 means."""
    eye = eye.copy()
    d = clearance.exact(eye)
    for attempt in range(20):
        if attempt == 10:   # only what is really short restarts (then the 1e-3 margin no longer applies)
            stuck = d < need_mm
            eye[stuck] = centre[stuck]
            d[stuck] = clearance.exact(eye[stuck])
        bad = d < need_mm + (1e-3 if attempt < 10 else 0.0)
        if not bad.any():
            break
        _, near = clearance.estimate(eye[bad])
        # Away from the nearest wall point when inside; towards it (back through the wall) when outside.
        away = (eye[bad] - near) * np.where(d[bad] < 0, -1.0, 1.0)[:, None]
        away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9)
        eye[bad] += np.maximum(need_mm + margin_mm - d[bad], 0.1)[:, None] * away
        d[bad] = clearance.exact(eye[bad])
    return eye, d


def _refined(mesh: trimesh.Trimesh, max_edge_mm: float) -> trimesh.Trimesh:
    """The same surface with edges split to <= max_edge_mm (manifold3d), or the mesh as it is."""
    import manifold3d

    m = manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                                            tri_verts=np.asarray(mesh.faces, np.uint32)))
    if m.status() != manifold3d.Error.NoError:
        return mesh
    r = m.refine_to_length(max_edge_mm).to_mesh()
    return trimesh.Trimesh(np.asarray(r.vert_properties)[:, :3].astype(np.float64),
                           np.asarray(r.tri_verts).astype(np.int64), process=False)


def _smooth_noise(rng: np.random.Generator, n: int, sigma: float, dims: int = 1) -> np.ndarray:
    """[n, dims] Gaussian-filtered white noise with unit standard deviation."""
    w = rng.standard_normal((n + int(6 * sigma) * 2, dims))
    s = gaussian_filter1d(w, max(sigma, 1e-3), axis=0, mode="wrap")[int(6 * sigma):][:n]
    return s / max(float(s.std()), 1e-9)


def _transport(dirs: np.ndarray, u0: np.ndarray) -> np.ndarray:
    """Parallel-transport a unit vector orthogonal to each of dirs: [N, 3] -> [N, 3]."""
    out = np.empty_like(dirs)
    u = u0
    for k, d in enumerate(dirs):
        u = u - np.dot(u, d) * d
        nu = np.linalg.norm(u)
        if nu < 1e-6:  # d turned onto u: pick any orthogonal vector
            u = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
            nu = np.linalg.norm(u)
        u = u / nu
        out[k] = u
    return out


class RoutePlanner:
    """Walks on the centerline tree: start in the upper trachea, go to targets, retreat, repeat."""

    def __init__(self, tree: CenterlineTree, conf: TrajectoryConf):
        self.tree, self.conf = tree, conf
        p = tree.points
        e = tree.edges
        self.graph = nx.Graph()
        self.graph.add_weighted_edges_from(
            (int(a), int(b), float(np.linalg.norm(p[a] - p[b]))) for a, b in e)
        self.depth = np.zeros(len(p))
        for n, d in nx.single_source_dijkstra_path_length(self.graph, tree.root).items():
            self.depth[n] = d
        self.parent = tree.parent_of()
        self.gen = np.array([tree.branches[b].generation for b in tree.node_branch]) if tree.branches \
            else np.zeros(len(p), int)
        trachea = [b for b in tree.branches if b.parent < 0]
        self.trachea_nodes = trachea[0].nodes if trachea else [tree.root]
        # Deepest reachable node on the way to each tip (the scope stops where the airway gets thin).
        self.goals = sorted({self._reachable(int(t)) for t in tree.tips()} - {tree.root})
        if not self.goals:
            raise AirwayError("no airway branch is wide enough for the scope",
                              f"lower TrajectoryConf.min_lumen_radius_mm (now {conf.min_lumen_radius_mm})")

    def _ancestors(self, node: int) -> list[int]:
        out = [node]
        while self.parent[out[-1]] >= 0:
            out.append(int(self.parent[out[-1]]))
        return out  # node -> root

    def _reachable(self, node: int) -> int:
        chain = self._ancestors(node)[::-1]  # root -> node
        ok = self.tree.radii[chain] >= self.conf.min_lumen_radius_mm
        last = len(chain) - 1 if ok.all() else max(int(np.argmin(ok)) - 1, 0)
        return int(chain[last])

    def target_node(self, target: np.ndarray) -> int:
        """The reachable centerline node to drive to for a target point (mm): down the branch nearest
        the target as far as the scope fits. AirwayError when the point lies farther than
        conf.target_max_gap_mm outside the airway."""
        target = np.asarray(target, float).reshape(3)
        d = np.linalg.norm(self.tree.points - target, axis=1)
        outside = d - self.tree.radii
        n = int(np.argmin(outside))
        if outside[n] > self.conf.target_max_gap_mm:
            raise AirwayError(
                f"target ({target[0]:.1f}, {target[1]:.1f}, {target[2]:.1f}) mm is {outside[n]:.1f} mm outside "
                f"the airway, unreachable (more than {self.conf.target_max_gap_mm:g} mm; nearest centerline "
                f"point {self.tree.points[n].round(1).tolist()})",
                "give a point in or near the airway, in the airway's CT frame (mm), or drop --target")
        return self._reachable(n)

    def route(self, rng: np.random.Generator, length_mm: float, target: int | None = None) -> list[int]:
        """A node walk of at least length_mm: start -> goal -> retreat -> goal ..."""
        c = self.conf
        tn = self.trachea_nodes
        f = rng.uniform(*c.start_fraction)
        walk = [int(tn[min(int(f * len(tn)), len(tn) - 1)])]
        total = 0.0
        while total < length_mm:
            goal = target if target is not None else int(rng.choice(self.goals))
            if target is not None:  # back up to the upper trachea, then in again
                back = int(tn[min(int(rng.uniform(*c.start_fraction) * len(tn)), len(tn) - 1)])
            else:  # back to a random proximal ancestor (a bifurcation higher up), then to the next goal
                chain = [n for n in self._ancestors(goal) if self.gen[n] < max(self.gen[goal], 1)]
                back = int(chain[int(rng.integers(len(chain)))]) if chain else int(tn[0])
            for end in (goal, back):
                seg = nx.shortest_path(self.graph, walk[-1], end, weight="weight")[1:]
                total += sum(self.graph[a][b]["weight"] for a, b in zip([walk[-1]] + seg[:-1], seg))
                walk += seg
            if len(walk) < 2:
                raise AirwayError("the centerline has no route from the trachea to a branch",
                                  "check the airway's centerline (`gabl prior info`)")
        return walk


def _speed_profile(rng: np.random.Generator, n: int, conf: TrajectoryConf) -> np.ndarray:
    """[n] signed speed mm/s (negative = pull back) at conf.fps."""
    v = np.empty(0)
    while len(v) < n:
        u = rng.uniform()
        if u < conf.p_pause:
            seg = np.zeros(int(rng.uniform(*conf.pause_s) * conf.fps))
        elif u < conf.p_pause + conf.p_back:
            speed = rng.uniform(*conf.speed_mm_s)
            dist = rng.uniform(*conf.back_mm)
            k = max(int(dist / speed * conf.fps), 1)
            seg = np.concatenate([-speed * np.ones(k), speed * np.ones(k)])  # back, then forth
        elif u < conf.p_pause + conf.p_back + conf.p_fast:
            seg = rng.uniform(*conf.fast_mm_s) * np.ones(int(rng.uniform(0.4, 1.2) * conf.fps))
        else:
            seg = rng.uniform(*conf.speed_mm_s) * np.ones(int(rng.uniform(*conf.segment_s) * conf.fps))
        v = np.concatenate([v, seg])
    return gaussian_filter1d(v[:n], conf.speed_smooth_s * conf.fps)


def sample_trajectory(tree: CenterlineTree, clearance: LumenClearance, num_frames: int, seed: int,
                      conf: TrajectoryConf = TrajectoryConf(), target: np.ndarray | None = None) -> Trajectory:
    """A seeded scope trajectory of num_frames poses inside the lumen of `clearance.mesh`.

    target: optional [3] point (mm, CT frame) to drive to and back (AirwayError if outside the airway).
    """
    rng = np.random.default_rng(seed)
    planner = RoutePlanner(tree, conf)
    goal = None if target is None else planner.target_node(target)
    # Frames before the clip are simulated, not rendered (drawn only when asked: default streams unchanged).
    skip = int(rng.uniform(*conf.start_s) * conf.fps) if conf.start_s[1] > 0 else 0
    n = int(num_frames) + skip
    base = _speed_profile(rng, n, conf)
    reach = float(np.abs(base).sum() / conf.fps) * conf.trachea_speedup
    walk = planner.route(rng, reach + 2 * conf.tangent_window_mm + 1.0, goal)
    # Integrate the speed along the route, faster where the route is in the trachea.
    wp = tree.points[walk]
    wcum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
    wgen = planner.gen[walk]
    s = np.zeros(n)
    speed = np.zeros(n)
    for k in range(n):
        g = wgen[min(np.searchsorted(wcum, s[k - 1] if k else 0.0), len(wgen) - 1)]
        v = base[k] * (conf.trachea_speedup if g == 0 else 1.0)
        speed[k] = float(np.clip(v, -conf.max_speed_mm_s, conf.max_speed_mm_s))
        if k:
            s[k] = max(s[k - 1] + speed[k - 1] / conf.fps, 0.0)
    # Only the recorded clip gets poses (the clearance checks are the costly part).
    s, speed, n = s[skip:], speed[skip:], int(num_frames)

    P = tree.points[walk]
    R = tree.radii[walk]
    seg = np.diff(P, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = np.concatenate([[True], seg_len > 1e-9])
    walk = [w for w, k in zip(walk, keep) if k]
    P, R = P[keep], R[keep]
    seg = np.diff(P, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    # Distal direction of each segment: the scope always looks away from the trachea.
    sign = np.where(planner.depth[walk[1:]] >= planner.depth[walk[:-1]], 1.0, -1.0)
    seg_dir = seg / seg_len[:, None] * sign[:, None]

    s = np.clip(s, 0.0, cum[-1])
    centre = np.stack([np.interp(s, cum, P[:, k]) for k in range(3)], axis=1)
    radius = np.interp(s, cum, R)
    # Smoothed tangent: mean distal direction over +- window of arc length.
    offs = np.linspace(-conf.tangent_window_mm, conf.tangent_window_mm, 13)
    idx = np.clip(np.searchsorted(cum, np.clip(s[:, None] + offs, 0, cum[-1]), side="right") - 1,
                  0, len(seg_dir) - 1)
    tangent = seg_dir[idx].mean(axis=1)
    tangent = gaussian_filter1d(tangent, 2.0, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)

    u0 = np.cross(tangent[0], [1.0, 0, 0] if abs(tangent[0, 0]) < 0.9 else [0, 1.0, 0])
    n1 = _transport(tangent, u0 / np.linalg.norm(u0))
    n2 = np.cross(tangent, n1)

    sigma = conf.drift_period_s * conf.fps / 4
    drift = np.clip(_smooth_noise(rng, n, sigma, 2) / 2.0, -1, 1)  # within the unit disc mostly
    dn = np.linalg.norm(drift, axis=1, keepdims=True)
    drift = np.where(dn > 1, drift / np.maximum(dn, 1e-9), drift)
    offset = conf.drift_fraction * radius[:, None] * (drift[:, :1] * n1 + drift[:, 1:] * n2)

    # Shrink the drift wherever the camera would come near the wall (then smooth the factor).
    need = conf.min_clearance_mm + conf.clearance_margin_mm
    scales = np.array([1.0, 0.75, 0.5, 0.25, 0.0])
    factor = np.ones(n)
    for _ in range(3):
        ok = np.zeros(n, bool)
        for sc in scales:
            cand = factor * 0 + sc
            use = ~ok & (cand <= factor)
            d, _ = clearance.estimate(centre[use] + offset[use] * cand[use, None])
            good = d >= need
            sel = np.flatnonzero(use)[good]
            factor[sel] = sc
            ok[sel] = True
        factor[~ok] = 0.0
        w = int(sigma) | 1
        factor = gaussian_filter1d(minimum_filter1d(factor, w), sigma / 2)
        d, _ = clearance.estimate(centre + offset * factor[:, None])
        if np.all(d >= need):
            break
    eye = centre + offset * factor[:, None]
    # Check exactly; where the centerline itself is near the wall (real, extracted centerlines),
    # step away from the nearest wall point until the camera is clear.
    eye, d = keep_inside(eye, centre, clearance, conf.min_clearance_mm, conf.clearance_margin_mm)
    if (d < conf.min_clearance_mm).any():
        raise AirwayError(f"{int((d < conf.min_clearance_mm).sum())} camera positions could not be kept "
                          f"{conf.min_clearance_mm:g} mm inside the wall (the centerline leaves the lumen)",
                          "check the airway mesh and its centerline (`gabl prior show`)")

    # View: the tangent tilted by a smooth random angle (|tilt| <= max), then a smooth roll.
    tilt = np.radians(conf.tilt_std_deg) * _smooth_noise(rng, n, sigma, 2)
    mag = np.linalg.norm(tilt, axis=1)
    tilt *= (np.minimum(mag, np.radians(conf.max_tilt_deg)) / np.maximum(mag, 1e-9))[:, None]
    mag = np.linalg.norm(tilt, axis=1)
    lateral = (tilt[:, :1] * n1 + tilt[:, 1:] * n2) / np.maximum(mag, 1e-9)[:, None]
    view = np.cos(mag)[:, None] * tangent + np.sin(mag)[:, None] * lateral
    up = _transport(view, n1[0] - np.dot(n1[0], view[0]) * view[0])
    roll = rng.uniform(0, 2 * np.pi) + np.cumsum(
        np.radians(conf.roll_rate_std_deg_s) * _smooth_noise(rng, n, sigma)[:, 0]) / conf.fps
    poses = look_at(eye, eye + view, roll, up_hint=up)
    return Trajectory(poses=poses, route_s=s, speed=speed, clearance=d, fps=conf.fps)
