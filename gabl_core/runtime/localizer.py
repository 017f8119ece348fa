"""The streaming localizer: the two ONNX graphs + a prior bundle + the fusion rule, frame by frame.

Used by the ROS node and by `gabl evaluate`. numpy + onnxruntime only (no torch).

    loc = Localizer(model_dir, bundle, threads=2)
    out = loc.step(prepare_image(frame, loc.input_size))   # -> StepResult
    loc.reset()                                             # new video / time jumped back
    loc.set_pose(T_ct_cam)                                  # a registration: track from this pose
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..camera import Intrinsics
from ..errors import GablError, ModelError
from ..model.depth_conf import decode_depth
from ..model.posevec import pose_from_offset_vector, pose_vector   # numpy only: the 9-d vectors of the contract
from ..prior.anchors import fine_frames
from ..prior.bundle import PriorBundle
from .anchor_filter import AnchorFilter, AnchorFilterConfig
from .covariance import CovarianceConfig, covariance_from_logvar, scale_blocks
from .depth_match import DepthMatch, DepthMatchConfig
from .fusion import Fusion, FusionConfig
from .onnx_model import DEPTH_FIX, DEPTH_NET, ModelInfo, load_depth_net, load_model, zeros_state
from .photometric import PhotometricConfig, PhotometricMatch, best_roll
from .preprocess import ImageError, to_model_input
from .roll_filter import RollFilter, RollFilterConfig
from .wall_align import WallAlign, WallAlignConfig, WallTracker


@dataclass
class StepResult:
    """One frame's output. Poses are T_ct_cam [4, 4] in mm; covariance [6, 6] over (x y z rx ry rz)
    in mm^2 / rad^2, as published (covariance.py; the ROS boundary converts to m^2)."""
    T_ct_cam: np.ndarray
    mode: str                 # "detect" | "track": which pose the fusion rule output
    threshold_mm: float       # the fusion threshold tau this frame was decided with
    covariance: np.ndarray
    anchor: int               # selected anchor index k (after the anchor filter, if on)
    anchor_model: int         # the model's own argmax anchor (what the paper's detector takes)
    branch: int               # branch id of the output camera centre (nearest centerline node)
    branch_name: str
    T_detect: np.ndarray      # T_frame[k] @ fine (the anchor's reference frame, or its pose: ModelInfo.fine_frame);
                              # with PhotometricConfig.roll its rotation is anchor k's turned by the match's roll
    T_detect_model: np.ndarray   # T_frame[anchor_model] @ fine: the paper's detection (= T_detect with the filter
                                 # and the photometric match off)
    T_track: np.ndarray       # T_fused_prev @ track, the paper's previous fused pose moved by the tracker's offset
                              # (the detected pose on the first frame after a reset)
    T_fused: np.ndarray       # the paper's fusion output (T_detect or T_track, by `mode`), before the wall alignment
    aligned: str              # what T_ct_cam is: "detect" or "previous" (that pose aligned to the wall), "off" (T_fused)
    wall_rms_mm: float        # the output's RMS point-to-plane residual against the wall (nan: not aligned)
    position: int             # frames seen since reset, as fed to the model
    latency_ms: float         # model + decode + fusion time of this step


class Localizer:
    """One patient's causal localizer: step() per frame, reset() for a new procedure. Not thread-safe:
    call both from one thread (the node's inference worker; its ~/reset only sets a flag for it)."""

    def __init__(self, model_dir: str | Path | None, bundle: PriorBundle, threads: int = 2,
                 fusion: FusionConfig = FusionConfig(), anchor_filter: AnchorFilterConfig = AnchorFilterConfig(),
                 photometric: PhotometricConfig = PhotometricConfig(),
                 roll_filter: RollFilterConfig = RollFilterConfig(), covariance: CovarianceConfig = CovarianceConfig(),
                 depth_match: DepthMatchConfig = DepthMatchConfig(), wall_align: WallAlignConfig = WallAlignConfig()):
        """model_dir: folder with anchor_encoder.onnx + frame_step.onnx (None: the shipped model);
        anchor_filter: the Bayes filter over the anchor tree (anchor_filter.py; enabled=False: the paper's argmax);
        photometric: the shading-vs-anchor-depth score added to the model's logits (photometric.py);
        roll_filter: the match's roll integrated over frames (roll_filter.py; only with photometric.roll);
        covariance: what the published covariance holds (covariance.py);
        depth_match: the depth network's depth map against the anchors' (depth_match.py; runs where the model
        folder has depth_net.onnx and tau > 0, and with views_only only on a prior with view sets);
        wall_align: the network's depth fitted to the airway's wall (wall_align.py; runs where the folder has
        depth_net.onnx and the prior its surface).
        Raises ModelError (missing / corrupt model) or BundleError (bundle made for another model)."""
        self.anchor_sess, self.frame_sess, self.info = load_model(model_dir, threads)
        info: ModelInfo = self.info
        bundle.check_compatible(info.depth_size, info.depth_intrinsics)
        self.bundle = bundle
        self.fusion = Fusion(fusion)
        self.covariance = covariance
        self.anchor_filter = (AnchorFilter(bundle.anchor_positions, bundle.filter_edges(), anchor_filter)
                              if anchor_filter.enabled else None)
        self.photometric = (PhotometricMatch(bundle.anchor_depths, bundle.intrinsics, photometric)
                            if photometric.weight > 0 else None)
        self.depth_config = depth_match   # what was asked (the match runs only where the folder has the network)
        self.wall_config = wall_align
        wanted_align = wall_align.enabled and bundle.has_surface
        wanted = wanted_align or (depth_match.tau > 0 and (bundle.view_sets > 1 or not depth_match.views_only))
        camera = {"intrinsics": info.intrinsics.to_dict(), "depth_intrinsics": info.depth_intrinsics.to_dict()}
        depth_net = load_depth_net(model_dir, info.input_size, info.depth_size, threads, camera) if wanted else None
        self.depth_sess, self.depth_match = None, None
        self.wall_tracker = None
        if depth_net is not None:   # the network's encoding of depth (scale, no-hit depth) is the one matched
            self.depth_sess, net = depth_net
            self.depth_scale_mm, self.no_hit_mm = net.depth_scale_mm, net.no_hit_mm
            if depth_match.tau > 0 and (bundle.view_sets > 1 or not depth_match.views_only):
                self.depth_match = DepthMatch(bundle.anchor_depths, bundle.intrinsics,
                                              replace(depth_match, depth_scale_mm=net.depth_scale_mm,
                                                      no_hit_mm=net.no_hit_mm))
            if wanted_align:
                self.wall_tracker = WallTracker(WallAlign(bundle.surface_points, bundle.surface_normals,
                                                          bundle.intrinsics, wall_align))
        self.roll_filter = (RollFilter(photometric.angles, roll_filter)
                            if self.photometric is not None and photometric.roll and roll_filter.enabled else None)
        self._branches = {b.id: b for b in bundle.tree.branches}
        # CenterlineTree.nearest_branch, with its KD-tree built once instead of per frame (~1 ms each).
        self._nodes = cKDTree(bundle.tree.points)
        # What the fine offsets are relative to, per anchor (the function training uses too).
        self.fine_frames = fine_frames(bundle.anchor_poses, bundle.canonical_from_ct, info.fine_frame)
        self.embedding = self._anchor_embedding()
        self.reset()

    def depth_match_status(self) -> str:
        """Whether the depth match runs, and if not, why (for the node's start-up line)."""
        c = self.depth_config
        if self.depth_match is not None:
            return f"depth match on (tau {c.tau:g})"
        if c.tau <= 0:
            return "depth match off (tau 0)"
        if c.views_only and self.bundle.view_sets == 1:
            return ("depth match off: the prior has no view sets (rebuild it with `gabl prior build --views 12x4,24x4`, "
                    "or set depth_match_views_only:=false)")
        return f"depth match off: the model folder has no {DEPTH_NET}"

    def wall_align_status(self) -> str:
        """Whether the wall alignment runs, and if not, why (for the node's start-up line)."""
        if self.wall_tracker is not None:
            return f"wall alignment on (switch margin {self.wall_config.switch_margin_mm:g} mm)"
        if not self.wall_config.enabled:
            return "wall alignment off (disabled)"
        if not self.bundle.has_surface:
            return ("wall alignment off: the prior has no surface (built before it; add it with "
                    "`gabl prior add-surface PRIOR AIRWAY`)")
        return f"wall alignment off: the model folder has no {DEPTH_NET}"

    @property
    def input_size(self) -> tuple[int, int]:
        """(H, W) of the RGB frames step() takes."""
        return self.info.input_size

    @property
    def intrinsics(self) -> Intrinsics:
        """The camera the model was trained for, at input_size."""
        return self.info.intrinsics

    def _anchor_embedding(self) -> np.ndarray:
        """[K, D]: from the bundle's cache for this model hash, else from the anchor encoder (cached)."""
        b, info = self.bundle, self.info
        cached = b.embeddings.get(info.model_hash)
        if cached is not None and cached.shape == (b.num_anchors, info.embed_dim):
            return np.ascontiguousarray(cached, np.float32)
        T_can = b.canonical_from_ct[None] @ b.anchor_poses            # [K, 4, 4] in the canonical airway frame
        pose = pose_vector(T_can, info.anchor_scale_mm)
        # One view set at a time: each is one anchor tree, and the graph stays [K/V, K/V] (prior/bundle.py).
        adjacency = b.anchor_adjacency(view_set=0)
        emb = np.concatenate([
            self.anchor_sess.run(["anchor_embedding"], {"anchor_depth": b.anchor_depths[s, None].astype(np.float32),
                                                        "anchor_pose": pose[s], "adjacency": adjacency})[0]
            for s in map(b.view_set, range(b.view_sets))])
        if emb.shape != (b.num_anchors, info.embed_dim) or not np.all(np.isfinite(emb)):
            raise ModelError(f"the anchor encoder returned {list(emb.shape)} (finite: {np.all(np.isfinite(emb))}), "
                             f"expected [{b.num_anchors}, {info.embed_dim}] finite values", "re-export the model")
        b.embeddings[info.model_hash] = emb
        return emb

    def reset(self) -> None:
        """Forget the video: empty KV cache, position 0, fusion threshold at base, no previous pose,
        no anchor belief."""
        self.past_key, self.past_value = zeros_state(self.info)
        self.position = 0
        self.fusion.reset()
        if self.anchor_filter is not None:
            self.anchor_filter.reset()
        if self.roll_filter is not None:
            self.roll_filter.reset()
        if self.wall_tracker is not None:
            self.wall_tracker.reset()
        self.T_prev: np.ndarray | None = None
        self.cov_prev: np.ndarray | None = None
        self._given = False   # T_prev was given by set_pose: the next frame tracks from it without an offset

    def set_pose(self, T_ct_cam: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """A known pose of the scope now (a registration: the node's /initialpose, or a video known to start at a
        place): the next frame is tracked from it, as from the last output, by the
        paper's tracker (with no offset for that frame) and by the wall alignment (which fits it to that frame's
        depth and keeps it unless a re-detection fits better by the margin). The model's causal state is kept.
        T_ct_cam: [4, 4] (mm, CT frame); covariance: [6, 6] (x y z mm^2, rx ry rz rad^2; default 1 mm and 1 deg
        per axis, squared; the tracker's offset variance is added on that frame as on any). Not valid: GablError,
        nothing changed (docs/model.md, "Wall alignment": what a true start gives)."""
        fix = "pass a rotation (orthonormal, det +1) and a translation in mm, last row 0 0 0 1"
        try:
            T = np.asarray(T_ct_cam, np.float64)
            cov = (np.diag([1.0] * 3 + [np.radians(1.0) ** 2] * 3) if covariance is None
                   else np.asarray(covariance, np.float64))
        except (TypeError, ValueError) as e:
            raise GablError(f"set_pose takes numbers: {e}", fix) from None
        if T.shape != (4, 4):
            raise GablError(f"set_pose takes a [4, 4] T_ct_cam, got {list(T.shape)}", fix)
        R = T[:3, :3]
        problem = ("is not finite" if not np.all(np.isfinite(T)) else
                   "has a last row other than 0 0 0 1" if not np.allclose(T[3], [0, 0, 0, 1]) else
                   "has a rotation that is not orthonormal" if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) else
                   "has a reflection (det -1), not a rotation" if np.linalg.det(R) < 0 else None)
        if problem:
            raise GablError(f"set_pose's T_ct_cam {problem}", fix)
        if (cov.shape != (6, 6) or not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T)
                or np.linalg.eigvalsh(cov).min() < -1e-9):
            raise GablError(f"set_pose's covariance must be a finite, symmetric, positive semi-definite [6, 6] "
                            f"matrix, got {list(cov.shape)}", "pass x y z (mm^2) and rx ry rz (rad^2), or none")
        self.T_prev, self.cov_prev, self._given = T.copy(), cov, True
        self.fusion.started, self.fusion.threshold_mm = True, self.fusion.conf.base_mm
        if self.wall_tracker is not None:
            self.wall_tracker.start_from(T)

    def step(self, rgb: np.ndarray) -> StepResult:
        """rgb: [H, W, 3] uint8 RGB at input_size, FoV-masked (see prepare_image) -> StepResult."""
        t0 = time.perf_counter()
        if rgb.shape != (*self.input_size, 3) or rgb.dtype != np.uint8:
            raise ImageError(f"step() takes [{self.input_size[0]}, {self.input_size[1]}, 3] uint8 RGB, "
                             f"got {rgb.dtype} {list(rgb.shape)}", "pass prepare_image(img, loc.input_size)")
        x = to_model_input(rgb)
        feeds = {"rgb": x, "anchor_embedding": self.embedding,
                 "past_key": self.past_key, "past_value": self.past_value,
                 "position": np.array([self.position], np.int64)}
        out = dict(zip([o.name for o in self.frame_sess.get_outputs()], self.frame_sess.run(None, feeds)))
        bad = [k for k in ("anchor_logits", "fine_pose", "fine_logvar", "track_pose", "track_logvar")
               if not np.all(np.isfinite(out[k]))]
        if bad:   # before the state moves on: this frame is lost, the video is not
            raise ModelError(f"the frame step returned non-finite {', '.join(bad)}",
                             "re-export the model from a checkpoint whose training loss stayed finite")
        if self.depth_sess is not None:
            out["log_depth"] = self.depth_sess.run(["log_depth"], {"rgb": x})[0]
            if not np.all(np.isfinite(out["log_depth"])):
                raise ModelError(f"the depth network ({DEPTH_NET}) returned non-finite depth",
                                 DEPTH_FIX)
        position = self.position
        # The filters, the fusion and the wall tracker move on inside; put them back if the frame fails before its end.
        saved = (None if self.anchor_filter is None else self.anchor_filter.belief,
                 None if self.roll_filter is None else self.roll_filter.state(),
                 None if self.wall_tracker is None else self.wall_tracker.state(),
                 self.fusion.threshold_mm, self.fusion.started)
        try:
            return self._decode(out, rgb, position, t0)
        except BaseException:
            if self.anchor_filter is not None:
                self.anchor_filter.belief = saved[0]
            if self.roll_filter is not None:
                self.roll_filter.restore(saved[1])
            if self.wall_tracker is not None:
                self.wall_tracker.restore(saved[2])
            self.fusion.threshold_mm, self.fusion.started = saved[3:]
            raise

    def _decode(self, out: dict, rgb: np.ndarray, position: int, t0: float) -> StepResult:
        """The frame step's outputs (and its image) -> StepResult; the state moves on at the end, all of it at once."""
        info = self.info
        k_model = int(out["anchor_index"].reshape(-1)[0])
        fine = pose_from_offset_vector(out["fine_pose"].reshape(9), info.fine_scale_mm)
        logits = np.asarray(out["anchor_logits"], np.float64).reshape(-1)
        if self.photometric is not None:   # a second, model-free opinion on the anchor (photometric.py)
            Q, corr = self.photometric.correlate(rgb, info.intrinsics)
            ncc, roll = best_roll(corr)
            logits = logits + self.photometric.conf.weight * ncc
        if self.depth_match is not None:   # the depth network's depth against the anchors' (depth_match.py)
            depth_score, depth_roll = self.depth_match.scores(out["log_depth"][0, 0])
            logits = logits + depth_score
        if self.anchor_filter is not None:
            k = self.anchor_filter.update(logits)
        else:   # the paper's detector: the argmax (the model's own unless a match's score moved it)
            k = k_model if self.photometric is None and self.depth_match is None else int(logits.argmax())
        # The regressor's offset is conditioned on the model's anchor (inside the graph), but the filtered
        # anchor is mostly its tree neighbour, and there the same offset measured better than none
        # (validation airways: docs/model.md, "The anchor filter").
        T_detect_model, T_detect = self.fine_frames[k_model] @ fine, self.fine_frames[k] @ fine
        R_k = self.bundle.anchor_poses[k, :3, :3]
        if self.depth_match is not None and self.depth_match.conf.roll:
            T_detect[:3, :3] = R_k @ Rotation.from_rotvec([0.0, 0.0, depth_roll[k]]).as_matrix()
        elif self.photometric is not None and self.photometric.conf.roll:
            # The match's roll (over time, with the roll filter) replaces the fine rotation; NaN: no shading yet.
            r = roll[k] if self.roll_filter is None else self.roll_filter.update(corr[k], R_k, Q)
            if np.isfinite(r):
                T_detect[:3, :3] = R_k @ Rotation.from_rotvec([0.0, 0.0, r]).as_matrix()
        cov_detect = covariance_from_logvar(out["fine_logvar"], info.fine_scale_mm)
        if self.anchor_filter is not None and self.covariance.spread:   # where else the scope could be
            cov_detect[:3, :3] += self.anchor_filter.spread(self.bundle.anchor_positions, T_detect[:3, 3])
        cov_offset = covariance_from_logvar(out["track_logvar"], info.track_scale_mm)
        offset = None if self.T_prev is None else np.eye(4) if self._given else pose_from_offset_vector(
            out["track_pose"].reshape(9), info.track_scale_mm)
        T_track = T_detect if offset is None else self.T_prev @ offset
        T_fused, mode, tau = self.fusion.update(T_detect, None if self.T_prev is None else T_track)
        T_out, aligned, wall_rms = T_fused, "off", float("nan")
        if self.wall_tracker is not None:   # the depth fitted to the wall (wall_align.py)
            depth_mm = decode_depth(out["log_depth"][0, 0], self.depth_scale_mm, self.no_hit_mm)
            T_out, wall_rms, aligned = self.wall_tracker.update(T_fused, depth_mm, offset)
        cov = cov_detect if mode == "detect" else self.cov_prev + cov_offset
        branch = int(self.bundle.tree.node_branch[self._nodes.query(T_out[:3, 3])[1]])
        b = self._branches.get(branch)
        name = (b.name if b and b.name else f"branch {branch}" + (f" (generation {b.generation})" if b else ""))
        # The state moves on only now, all of it at once: a frame that fails above is lost whole.
        self.past_key, self.past_value = out["present_key"], out["present_value"]
        self.position += 1
        # cov_prev stays unscaled: the published c (C_prev + Q) is what the calibration measured.
        # The paper's fusion goes on from its own output: the wall tracker keeps the aligned one.
        self.T_prev, self.cov_prev, self._given = T_fused.copy(), cov, False
        return StepResult(T_ct_cam=T_out, mode=mode, threshold_mm=float(tau), T_fused=T_fused, aligned=aligned,
                          wall_rms_mm=wall_rms,
                          covariance=scale_blocks(cov, self.covariance.translation_scale,
                                                  self.covariance.rotation_scale), anchor=k,
                          anchor_model=k_model, branch=branch, branch_name=name, T_detect=T_detect,
                          T_detect_model=T_detect_model, T_track=T_track, position=position,
                          latency_ms=1e3 * (time.perf_counter() - t0))
