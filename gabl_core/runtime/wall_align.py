"""Wall alignment: the frame's depth, lifted to 3D, fitted to the CT airway's wall (not in the paper).

The anchors place the scope to within an anchor (or a branch off, when two bronchi look alike); the depth
network's depth map says much more: where the wall is, in mm, around the camera. Lifted to points in the
camera frame (z-buffer depth along the optical axis) and put in the CT frame by a pose T, they should lie on
the airway's surface. Point-to-plane ICP (nearest surface sample, its normal; damped Gauss-Newton with a Huber
weight) moves T until they do:

    r_i = n_i . (T p_i - q_i),   min_T  sum_i huber(r_i),   T <- exp(dx) T (about the points' centroid),   dx = -(J^T W J + D)^-1 J^T W r

Per frame the Localizer fits two starting poses and keeps one:
    fused    the paper's fusion output (detection or tracker), aligned: re-detection
    previous the previous output, aligned: tracking against the wall (the scope moves ~0.5 mm a frame)
The previous one is kept unless the fused one fits the wall better by `switch_margin_mm` (RMS residual), so a
good lock is not given up for a look-alike bronchus, and a wrong start is left as soon as a detection fits.
A tube's wall does not fix the position along its axis nor the roll about it; the damping D keeps the fit
where it started in those directions, and the far wall (a bend, a bifurcation) fixes them where it is seen.

Shared by the node and the evaluator through the Localizer. Needs the prior's surface (`gabl prior build`
writes it) and the depth network (the model folder's depth_net.onnx). Measured in docs/model.md, "Wall
alignment".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..camera import Intrinsics, fov_radius_map


@dataclass(frozen=True)
class WallAlignConfig:
    """Numbers of the wall alignment (docs/model.md, "Wall alignment"; chosen on validation airways)."""
    enabled: bool = True
    switch_margin_mm: float = 0.3   # the fused pose replaces the tracked one only if its RMS residual is lower by
                                    # this (val3 + val4: 0.3 7.41 mm, 0.2 7.68, 0.1 8.25, 0.5 8.92, 0 11.37)
    max_depth_mm: float = 100.0     # depth beyond this is left out (no hit reads 200 mm; chosen on val3 + val4:
                                    # 100 7.27 mm, 60 7.41, 40 7.78; docs/results/selection_val2.md, rule 28)
    redetect_beyond_mm: float = 3.0  # a re-detection nearer the previous output than this is not fitted on its own
                                     # (the two would fit to the same pose; it halves the time on most frames)
    stride: int = 3                 # every stride-th depth pixel in u and v (64 x 64 -> ~330 points)
    fov: float = 0.95               # pixels within this fraction of the image's half size (the scope's circle)
    iterations: int = 6             # Gauss-Newton steps at most (one nearest-sample query each, ~0.4 ms)
    tolerance_mm: float = 0.05      # stop when a step moves no point by more than about this
    huber_mm: float = 1.0           # residuals beyond this weigh as |r| (a wrong depth pixel does not pull)
    max_distance_mm: float = 8.0    # points farther than this from the surface take no part (another branch)
    damping_rotation: float = 100.0     # D's rotation entries (mm^2 / rad^2; J^T J's are ~1e4-1e5)
    damping_translation: float = 0.01   # D's translation entries (J^T J's ~1e2): holds only what the wall leaves free
    min_points: int = 20            # fewer valid depth points: no alignment this frame
    switch_after_frames: int = 0    # also take the re-detection after this many frames in a row of it lying beyond
                                    # redetect_beyond_mm from the output, each within consistent_mm of the one
                                    # before, however it fits (where the wall cannot tell: smooth tubes; 0: off;
                                    # 15-60 lost on val2 and val3 + val4: selection_val2.md, rule 28d)
    consistent_mm: float = 5.0      # how near consecutive re-detections must be to count as one persistent answer
    fit_scale: bool = False         # also fit one scale of the frame's depth (the network may read a wide airway as
                                    # a narrow one nearer); off: the depth as the network gives it (on lost on
                                    # val2 and val3 + val4: selection_val2.md, twenty-eighth session, last)
    scale_damping: float = 100.0    # D's entry for the log scale (J^T J's ~1e4): keeps it near 1 where the wall cannot tell
    detection_pull: float = 0.0     # weight (as of that many points) of the squared distance from the fit's camera
                                    # centre to the re-detection's: where the wall leaves the position free (along
                                    # a smooth tube) it follows the detections instead of staying put (0: off;
                                    # 1-10 lost on val2 and val3 + val4: selection_val2.md, rule 28c)
    predict_motion: bool = False    # the previous output is first moved by the pose tracker's offset (this frame's
                                    # motion as the network reads it), then fitted: along a smooth tube, where the
                                    # wall leaves the position free, the output moves with the scope instead of
                                    # staying where it was (off: lost on val2, won on val3 + val4;
                                    # selection_val2.md, rule 29)
    redetect_iterations: int = 0    # Gauss-Newton steps at most for the re-detection's fit (0: `iterations`): a
                                    # lock fitted over many frames is compared with a pose fitted once (20:
                                    # won on val3 + val4, lost on val2's smooth walls; selection_val2.md,
                                    # twenty-ninth session's second rule; on val5's CT walls −3.3 mm, 90%
                                    # interval [−14.4, +4.5], from two cases that swap locks: rule 29d)
    challenger: bool = False        # keep the aligned re-detection over frames as a second hypothesis, fitted
                                    # again each frame like the lock, so the two compare after equal fitting
                                    # (lost on both sets: the same rule)
    evidence_frames: int = 0        # judge the lock and one challenger (the re-detection, kept and fitted each frame
                                    # like the lock) by their squared residuals averaged over about this many frames
                                    # (an exponential mean), not by one frame's: a look-alike bronchus that fits
                                    # better for a frame does not take a right lock, a right re-detection that
                                    # keeps fitting better does take a wrong one (0: one frame's, as before;
                                    # 5-30 lost on val5: selection_val2.md, thirtieth session's second rule)
    free_space_mm: float = 0.0      # added to the judge's residual per unit share of the depth rays whose midpoint
                                    # (half the depth along the ray) lies outside the airway, behind a wall: at the
                                    # right pose the camera sees through lumen only, at a look-alike place whose
                                    # walls fit the points it often would see through tissue (0: off; 1-10
                                    # lost on val5: selection_val2.md, thirtieth session's third rule)
    outlier_mm: float = 0.0         # in the residual that judges (returned by `align`), a point with no wall within
                                    # max_distance_mm counts as one this far from it (Huber-weighted like the
                                    # rest): a pose where only the near wall fits, and the far depth (down the
                                    # lumen, a bifurcation) lands in no airway, judges worse than one where all
                                    # of it fits (0: such points left out of the judge, as of the fit; 2 equal
                                    # on val3 + val4: selection_val2.md, thirtieth session's rule)
    axis_gain: float = 0.0          # on a frame the lock is kept, it moves along its optical axis by this share of the
                                    # re-detection's offset along that axis (aligned where it was fitted: beyond
                                    # redetect_beyond_mm; not with evidence_frames), where the re-detection lies
                                    # within axis_lateral_mm of the axis (the same tube): the wall does not fix the
                                    # place along a tube, the detections do, noisily, so the lock follows their
                                    # running mean there (0: off; 0.1 on val6: -0.55 mm, 90% interval [-1.73,
                                    # +0.66], not adopted; selection_val2.md, thirty-first session's rule)
    axis_lateral_mm: float = 5.0    # how near the lock's optical axis a re-detection must lie to count as the same tube

    def __post_init__(self):
        for name in ("switch_margin_mm", "redetect_beyond_mm", "max_depth_mm", "fov", "tolerance_mm", "huber_mm", "max_distance_mm",
                     "damping_rotation", "damping_translation", "detection_pull", "consistent_mm", "scale_damping",
                     "outlier_mm", "free_space_mm", "axis_gain", "axis_lateral_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"WallAlignConfig.{name} must be a finite number >= 0, got {v}")
        if (self.stride < 1 or self.iterations < 1 or self.min_points < 1 or self.switch_after_frames < 0
                or self.redetect_iterations < 0 or self.evidence_frames < 0):
            raise ValueError(f"WallAlignConfig needs stride, iterations and min_points >= 1 and switch_after_frames, "
                             f"redetect_iterations, evidence_frames >= 0; got {self.stride}, {self.iterations}, "
                             f"{self.min_points}, {self.switch_after_frames}, {self.redetect_iterations}, "
                             f"{self.evidence_frames}")
        if self.axis_gain > 1:
            raise ValueError(f"WallAlignConfig.axis_gain is a share of the offset, 0 to 1, got {self.axis_gain}")
        if self.axis_gain > 0 and self.evidence_frames > 0:
            raise ValueError("WallAlignConfig.axis_gain does not run with evidence_frames (its rule keeps its own "
                             "lock); set one of them to 0")
        if self.max_depth_mm <= 0 or self.huber_mm <= 0:
            raise ValueError(f"WallAlignConfig.max_depth_mm and huber_mm must be > 0, got {self.max_depth_mm}, "
                             f"{self.huber_mm}")


class WallAlign:
    """Per patient: the surface's KD-tree, once. Per frame: `points(depth)`, then `align(T, points)`. Stateless."""

    def __init__(self, surface_points: np.ndarray, surface_normals: np.ndarray, intrinsics: Intrinsics,
                 conf: WallAlignConfig = WallAlignConfig()):
        """surface_points, surface_normals: [P, 3] mm and unit (the prior's); intrinsics: the depth maps' camera."""
        self.conf = conf
        self.V = np.asarray(surface_points, np.float64)
        self.N = np.asarray(surface_normals, np.float64)
        self.tree = cKDTree(self.V)
        c = conf.stride
        v, u = np.mgrid[0:intrinsics.height:c, 0:intrinsics.width:c]
        keep = fov_radius_map(intrinsics.height, intrinsics.width)[v, u] < conf.fov
        self._pix = (v[keep], u[keep])
        self._rays = np.stack([(u[keep] - intrinsics.cx) / intrinsics.fx, (v[keep] - intrinsics.cy) / intrinsics.fy,
                               np.ones(keep.sum())], 1)                                    # [P, 3], z = 1
        self._damp = np.diag([conf.damping_rotation] * 3 + [conf.damping_translation] * 3
                             + [conf.scale_damping] * conf.fit_scale)

    def points(self, depth_mm: np.ndarray) -> np.ndarray:
        """depth_mm: [h, w] z-buffer depth (mm; <= 0, inf or NaN: none) -> [P, 3] camera points (REP-103 optical)."""
        d = np.asarray(depth_mm, np.float64)[self._pix]
        ok = np.isfinite(d) & (d > 0) & (d < self.conf.max_depth_mm)
        return self._rays[ok] * d[ok, None]

    def align(self, T: np.ndarray, points: np.ndarray, toward: np.ndarray | None = None,
              iterations: int = 0) -> tuple[np.ndarray, float]:
        """T: [4, 4] T_ct_cam; points: [P, 3] camera points; toward: [3] mm, the centre the fit is pulled to with
        `detection_pull` (None: none); iterations: steps at most (0: the config's) -> (the aligned T [4, 4], RMS
        point-to-plane residual in mm of the points within max_distance_mm, Huber-weighted, without the pull, at
        the start of the last step taken (within about tolerance_mm of the returned pose once converged); inf where
        too few points take part). With `outlier_mm`, the points beyond max_distance_mm count in that residual as
        points outlier_mm from the wall; with `free_space_mm`, that times `blocked_share` at the returned pose is
        added."""
        c = self.conf
        T = np.array(T, np.float64)
        if len(points) < c.min_points:
            return T, np.inf
        rms = np.inf
        R, t, s = T[:3, :3].copy(), T[:3, 3].copy(), 1.0
        for _ in range(iterations or c.iterations):
            pw = s * points @ R.T + t
            dist, idx = self.tree.query(pw)
            n = self.N[idx]
            r = ((pw - self.V[idx]) * n).sum(1)
            a = np.abs(r)
            w = np.where(a < c.huber_mm, 1.0, c.huber_mm / np.maximum(a, 1e-12)) * (dist < c.max_distance_mm)
            sw = w.sum()
            if np.count_nonzero(dist < c.max_distance_mm) < c.min_points:   # points, not their Huber weights
                return T, np.inf
            rms = float(np.sqrt((w * r * r).sum() / sw))
            if c.outlier_mm > 0:   # judged on all the points: those no wall is near count at outlier_mm
                n_out = len(r) - np.count_nonzero(dist < c.max_distance_mm)
                w_out = min(1.0, c.huber_mm / c.outlier_mm)
                rms = float(np.sqrt(((w * r * r).sum() + n_out * w_out * c.outlier_mm ** 2) / (sw + n_out * w_out)))
            # Turned about the points' centroid, not the CT origin: rotation and translation stay apart.
            o = pw.mean(0)
            q = pw - o
            J = np.empty((len(q), 6 + c.fit_scale))            # d r / d (omega, v): p -> o + exp(omega)(p - o) + v
            J[:, 0] = q[:, 1] * n[:, 2] - q[:, 2] * n[:, 1]   # (p - o) x n, written out (np.cross is slow on small arrays)
            J[:, 1] = q[:, 2] * n[:, 0] - q[:, 0] * n[:, 2]
            J[:, 2] = q[:, 0] * n[:, 1] - q[:, 1] * n[:, 0]
            J[:, 3:6] = n
            if c.fit_scale:   # d r / d log s: the point moves along its ray from the camera centre t
                J[:, 6] = ((pw - t) * n).sum(1)
            Jw = J * w[:, None]
            H, g = Jw.T @ J + self._damp, Jw.T @ r
            if toward is not None and c.detection_pull > 0:   # + pull |t + v - toward|^2 (v: the step's translation)
                H[3:, 3:] += c.detection_pull * np.eye(3)
                g[3:] += c.detection_pull * (t - toward)
            dx = -np.linalg.solve(H, g)
            dR = Rotation.from_rotvec(dx[:3]).as_matrix()
            R, t = dR @ R, dR @ (t - o) + o + dx[3:6]
            if c.fit_scale:
                s *= float(np.exp(dx[6]))
            if np.linalg.norm(dx[3:6]) + np.linalg.norm(np.r_[dx[:3], dx[6:]]) * np.sqrt((q * q).sum(1).max()) < c.tolerance_mm:
                break
        T[:3, :3], T[:3, 3] = R, t
        if c.free_space_mm > 0 and np.isfinite(rms):
            rms += c.free_space_mm * self.blocked_share(T, points)
        return T, rms

    def blocked_share(self, T: np.ndarray, points: np.ndarray) -> float:
        """T: [4, 4] T_ct_cam; points: [P, 3] camera points -> the share of the rays to them whose midpoint lies
        outside the airway (the side of the nearest surface sample its outward normal points to, by more than
        huber_mm): what the camera could not see through at that pose."""
        mid = 0.5 * points @ T[:3, :3].T + T[:3, 3]
        _, idx = self.tree.query(mid)
        return float(np.mean(((mid - self.V[idx]) * self.N[idx]).sum(1) > self.conf.huber_mm))


class WallTracker:
    """The Localizer's rule over frames: the previous output (moved by the tracker's offset with
    `predict_motion`), aligned, unless the aligned re-detection (the paper's fused pose; fitted only where it is
    `redetect_beyond_mm` or more from the previous output; with `challenger`, or the last frame's re-detection
    aligned again, whichever fits better) fits the wall better by `switch_margin_mm`, or (with
    `switch_after_frames`) has disagreed with it, consistently, for that many frames in a row (with
    `evidence_frames`, `_update_by_evidence`'s rule instead). A kept lock moves along its optical axis toward the
    re-detection with `axis_gain` (`_along_axis`). `update` once per frame, `reset` at a new video. State (`state` / `restore`; the paper's fusion keeps its own): the previous
    output, the persistence count and the last re-detection's centre, the challenger, and the evidence."""

    def __init__(self, align: WallAlign):
        self.wall = align
        self.reset()

    def reset(self) -> None:
        self.previous: np.ndarray | None = None   # [4, 4] the last output
        self.challenger: np.ndarray | None = None   # [4, 4] the re-detection kept as a second hypothesis
        self.persisted = 0                        # frames in a row the re-detection has disagreed, consistently
        self._last_redetect: np.ndarray | None = None   # [3] that re-detection's centre
        self.evidence = (np.inf, np.inf)          # with evidence_frames: (lock, challenger) mean squared residual, mm^2

    def start_from(self, T: np.ndarray) -> None:
        """T: [4, 4] a known pose (a registration): the next frame tracks from it as from the last output."""
        self.reset()
        self.previous = np.array(T, np.float64)

    def state(self) -> tuple:
        """What `update` changes, for the Localizer to put back when a frame fails."""
        return self.previous, self.persisted, self._last_redetect, self.challenger, self.evidence

    def restore(self, state: tuple) -> None:
        self.previous, self.persisted, self._last_redetect, self.challenger, self.evidence = state

    def update(self, T_redetect: np.ndarray, depth_mm: np.ndarray,
               motion: np.ndarray | None = None) -> tuple[np.ndarray, float, str]:
        """T_redetect: [4, 4] this frame's re-detection; depth_mm: [h, w]; motion: [4, 4] the pose tracker's
        offset from the frame before (T_fused_prev^-1 T_track, in the camera frame), used with `predict_motion`
        (None: none) -> (T_out [4, 4], its RMS residual mm (with axis_gain, the kept fit's before its move along
        the axis), "detect" | "previous" | "off"). "detect": the
        re-detection aligned (or the challenger, with `challenger`); "off": too few depth points; T_out is
        T_redetect as given and the state does not move (the next frame tracks from the last aligned output, and
        with `predict_motion` moves it by that frame's offset only)."""
        pts, c, before = self.wall.points(depth_mm), self.wall.conf, self.state()
        previous = self.previous
        if previous is not None and motion is not None and c.predict_motion:
            previous = previous @ np.asarray(motion, np.float64)
        if c.evidence_frames:
            return self._update_by_evidence(np.asarray(T_redetect, np.float64), pts, previous, before)
        near = previous is not None and (
            np.linalg.norm(T_redetect[:3, 3] - previous[:3, 3]) < c.redetect_beyond_mm)
        toward = np.asarray(T_redetect, np.float64)[:3, 3]
        if near:
            self.persisted = 0
        else:
            same = self._last_redetect is not None and np.linalg.norm(toward - self._last_redetect) < c.consistent_mm
            self.persisted = self.persisted + 1 if same else 1
        self._last_redetect = toward
        T, rms, which = (None, np.inf, "detect") if near else (
            *self.wall.align(T_redetect, pts, toward, c.redetect_iterations), "detect")
        T_seen = np.asarray(T_redetect, np.float64) if T is None else T   # the re-detection, aligned where fitted
        if c.challenger and self.challenger is not None:   # fitted again, as the lock is
            T_c, rms_c = self.wall.align(self.challenger, pts, toward)
            if rms_c < rms:
                T, rms = T_c, rms_c
        challenger = None
        persistent = c.switch_after_frames > 0 and self.persisted >= c.switch_after_frames and np.isfinite(rms)
        if previous is not None and not persistent:
            T_kept, rms_kept = self.wall.align(previous, pts, toward)
            if not rms < rms_kept - c.switch_margin_mm:   # kept unless the re-detection fits better
                if c.challenger and np.isfinite(rms) and (
                        np.linalg.norm(T[:3, 3] - T_kept[:3, 3]) >= c.redetect_beyond_mm):
                    challenger = T
                T, rms, which = T_kept, rms_kept, "previous"
                if c.axis_gain > 0 and np.isfinite(rms):
                    T = self._along_axis(T, T_seen)
        if persistent:
            self.persisted = 0
        if not np.isfinite(rms):
            self.restore(before)
            return np.array(T_redetect, np.float64), float("nan"), "off"
        self.previous, self.challenger = T, challenger
        return T, rms, which

    def _along_axis(self, T: np.ndarray, T_seen: np.ndarray) -> np.ndarray:
        """T: [4, 4] the kept lock; T_seen: [4, 4] this frame's re-detection -> T moved along its optical axis by
        axis_gain of T_seen's offset along it, where T_seen lies within axis_lateral_mm of that axis (else T)."""
        c, z = self.wall.conf, T[:3, 2]
        dv = T_seen[:3, 3] - T[:3, 3]
        along = float(dv @ z)
        if np.linalg.norm(dv - along * z) >= c.axis_lateral_mm:   # another tube: a look-alike, not this one
            return T
        T = T.copy()
        T[:3, 3] += c.axis_gain * along * z
        return T

    def _update_by_evidence(self, T_redetect: np.ndarray, pts: np.ndarray, previous: np.ndarray | None,
                            before: tuple) -> tuple[np.ndarray, float, str]:
        """`update` with `evidence_frames`: the lock, the challenger and the re-detection fitted; the re-detection
        becomes the challenger where it is a new place (beyond redetect_beyond_mm of both) that fits better than
        the challenger by the margin, or continues it where it is the same place; the challenger replaces the lock
        once its mean squared residual is below the lock's by the margin (in RMS). A new challenger starts no
        better than the lock's mean, so it has to keep fitting better for frames to win."""
        c = self.wall.conf
        a = 1.0 / c.evidence_frames
        far = lambda A, B: np.linalg.norm(A[:3, 3] - B[:3, 3]) >= c.redetect_beyond_mm
        mean = lambda e, rms: rms * rms if not np.isfinite(e) else (1 - a) * e + a * rms * rms
        e_lock, e_chal = self.evidence
        if previous is None:   # the first frame: the re-detection, aligned
            T, rms = self.wall.align(T_redetect, pts, None, c.redetect_iterations)
            if not np.isfinite(rms):
                self.restore(before)
                return T_redetect.copy(), float("nan"), "off"
            self.previous, self.challenger, self.evidence = T, None, (rms * rms, np.inf)
            return T, rms, "detect"
        T_lock, rms_lock = self.wall.align(previous, pts)
        if not np.isfinite(rms_lock):
            self.restore(before)
            return T_redetect.copy(), float("nan"), "off"
        e_lock = mean(e_lock, rms_lock)
        chal, rms_chal = None, np.inf
        if self.challenger is not None:
            chal, rms_chal = self.wall.align(self.challenger, pts)
            if not (np.isfinite(rms_chal) and far(chal, T_lock)):   # lost, or merged into the lock
                chal, rms_chal, e_chal = None, np.inf, np.inf
        if far(T_redetect, T_lock):
            T_r, rms_r = self.wall.align(T_redetect, pts, None, c.redetect_iterations)
            if np.isfinite(rms_r) and far(T_r, T_lock):
                if chal is not None and not far(T_r, chal):      # the same place: the better fit goes on
                    if rms_r < rms_chal:
                        chal, rms_chal = T_r, rms_r
                elif chal is None or rms_r < rms_chal - c.switch_margin_mm:   # a new place
                    chal, rms_chal, e_chal = T_r, rms_r, max(rms_r * rms_r, e_lock)
        if chal is not None:
            e_chal = mean(e_chal, rms_chal)
            if np.sqrt(e_chal) < np.sqrt(e_lock) - c.switch_margin_mm:
                self.previous, self.challenger, self.evidence = chal, None, (e_chal, np.inf)
                return chal, rms_chal, "detect"
        self.previous, self.challenger, self.evidence = T_lock, chal, (e_lock, e_chal if chal is not None else np.inf)
        return T_lock, rms_lock, "previous"
