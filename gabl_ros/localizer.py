"""The `localizer` node: bronchoscope video in, camera pose in the CT frame out (real time).

    ros2 run gabl_ros localizer --ros-args -p prior:=PRIOR.npz [-p model:=MODEL_DIR]

Subscription callbacks never run the model: they queue the frame (at most `frame_queue` of them;
by default 1, so the newest frame replaces an unprocessed one, which is counted as dropped) and a
worker thread decodes, crops the circular field of view, runs one ONNX step and publishes with the
input's stamp. Parameters: config/localizer.yaml (descriptions below).
"""
from __future__ import annotations

import collections
import sys
import threading
import time
from pathlib import Path

import numpy as np

from gabl_core.errors import GablError
from gabl_core.runtime.anchor_filter import AnchorFilterConfig
from gabl_core.runtime.covariance import CovarianceConfig
from gabl_core.runtime.depth_match import DepthMatchConfig
from gabl_core.runtime.wall_align import WallAlignConfig
from gabl_core.runtime.photometric import PhotometricConfig
from gabl_core.runtime.fusion import FusionConfig

from . import conversions as cv

NODE_NAME = "localizer"
TRANSPORTS = ("auto", "raw", "compressed")
# image_transport:=auto takes frames from one input at a time; it switches to the other input once the one
# it takes has been silent this long (a replay of another bag, a driver restarted with another transport).
AUTO_SWITCH_S = 1.0
# Warn once when DDS reports this many image messages lost before they reached the node (large frames under
# best effort lose UDP fragments); /diagnostics counts them all (lost_in_transport).
LOST_WARN_MIN = 10
# The TF child frame when camera_frame_id is '' and an image comes without a frame_id.
FALLBACK_CAMERA_FRAME = "bronchoscope"

# name -> (default, description, (min, max) or None). Defaults match config/localizer.yaml.
PARAMS: dict[str, tuple[object, str, tuple | None]] = {
    "model": ("", "folder with anchor_encoder.onnx + frame_step.onnx ('' = the shipped real-time model)", None),
    "prior": ("", "the patient's prior bundle (.npz from `gabl prior build`), required", None),
    "image_topic": ("/bronchoscope/image_raw", "sensor_msgs/Image input (rgb8, bgr8, mono8, rgba8, bgra8)", None),
    "compressed_topic": ("/bronchoscope/image_raw/compressed", "sensor_msgs/CompressedImage input (jpeg, png)", None),
    "image_transport": ("auto", "which image input to take: raw (image_topic), compressed (compressed_topic), or "
                                "auto: whichever delivers, one at a time (a driver publishing both sends each "
                                "frame twice; set raw or compressed to spare it the other)", None),
    "camera_info_topic": ("/bronchoscope/camera_info", "sensor_msgs/CameraInfo (checked against the model's camera)", None),
    "pose_topic": ("/bronchoscope/pose", "geometry_msgs/PoseStamped output (metres)", None),
    "pose_covariance_topic": ("/bronchoscope/pose_with_covariance", "PoseWithCovarianceStamped output", None),
    "initial_pose_topic": ("/initialpose", "PoseWithCovarianceStamped input: a known pose of the scope in frame_id (a "
                                           "registration, with its covariance; all zeros: 1 mm and 1 deg): the next "
                                           "frame tracks from it ('' = none)", None),
    "path_topic": ("/bronchoscope/path", "nav_msgs/Path output (the last path_length poses)", None),
    "branch_topic": ("/bronchoscope/branch", "std_msgs/String output: the airway branch the scope is in", None),
    "markers_topic": ("/bronchoscope/markers", "latched MarkerArray: centerline and anchors (once)", None),
    "branch_marker_topic": ("/bronchoscope/branch_marker", "latched Marker: the current branch", None),
    "diagnostics_topic": ("/diagnostics", "diagnostic_msgs/DiagnosticArray output", None),
    "frame_id": ("ct", "frame of the output poses (the CT / airway frame)", None),
    "camera_frame_id": ("", "child frame of the published TF ('' = each image's header.frame_id, or "
                            "'bronchoscope' when that is empty)", None),
    "fusion_base_mm": (FusionConfig.base_mm, "fusion threshold tau after a detection (mm)", (0.0, 1000.0)),
    "fusion_slope_mm": (FusionConfig.slope_mm, "tau grows by this per consecutive tracking step (mm)", (0.0, 100.0)),
    "anchor_filter": (True, "Bayes filter over the anchor tree (false: the argmax anchor per frame; with "
                            "photometric_weight 0 the model's own, the paper's detector)", None),
    "anchor_filter_sigma_mm": (AnchorFilterConfig.sigma_mm, "anchor filter: geodesic motion per processed frame (mm)",
                               (0.01, 1000.0)),
    "anchor_filter_jump_prob": (AnchorFilterConfig.jump_prob,
                                "anchor filter: per-frame chance the scope is anywhere (recovery)", (1e-6, 1.0)),
    "covariance_spread": (CovarianceConfig.spread, "published covariance: add the anchor belief's spread about "
                                                   "the detected position to the heads' variance (with "
                                                   "anchor_filter; false: the heads' alone)", None),
    "covariance_translation_scale": (CovarianceConfig.translation_scale,
                                     "published covariance: multiply its translation block by this (calibration; "
                                     "2 was the best on the validation airways)", (1e-3, 1e6)),
    "covariance_rotation_scale": (CovarianceConfig.rotation_scale,
                                  "published covariance: multiply its rotation block by this (calibration; "
                                  "1.414 was the best on the validation airways)", (1e-3, 1e6)),
    "photometric_weight": (PhotometricConfig.weight, "weight of the photometric match (the frame's shading against "
                                                     "each anchor's depth map) added to the model's anchor logits "
                                                     "(0 = off: the model alone)", (0.0, 100.0)),
    "photometric_roll": (PhotometricConfig.roll, "detected rotation: the selected anchor's, turned by the photometric "
                                                 "match's roll (false: from the model's fine offset)", None),
    "depth_match_tau": (DepthMatchConfig.tau, "depth match (where the model folder has depth_net.onnx): the network's "
                                              "depth map against each anchor's, -d2 / tau added to the anchor logits "
                                              "(0 = off)", (0.0, 1e6)),
    "depth_match_roll": (DepthMatchConfig.roll, "detected rotation: the selected anchor's, turned by the depth match's "
                                                "roll (false: the photometric match's)", None),
    "depth_match_views_only": (DepthMatchConfig.views_only, "depth match: only on a prior with view sets "
                                                            "(`gabl prior build --views`)", None),
    "depth_match_offset_invariance": (DepthMatchConfig.offset_invariance,
                                      "depth match: the share of the frame's and each anchor's mean depth offset "
                                      "left out of their distance (0: the whole difference; 1: the shape alone)",
                                      (0.0, 1.0)),
    "wall_align": (WallAlignConfig.enabled, "fit the depth network's depth to the prior's airway wall (where the model "
                                            "folder has depth_net.onnx and the prior its surface; `gabl prior "
                                            "add-surface` gives an older prior one)", None),
    "wall_align_switch_margin_mm": (WallAlignConfig.switch_margin_mm,
                                    "wall alignment: the re-detected pose replaces the tracked one where its RMS "
                                    "residual is lower by this (mm)", (0.0, 100.0)),
    "wall_align_max_depth_mm": (WallAlignConfig.max_depth_mm, "wall alignment: depth beyond this is left out (mm)",
                                (1.0, 1000.0)),
    "wall_align_predict_motion": (WallAlignConfig.predict_motion, "wall alignment: move the previous output by the "
                                                                  "pose tracker's offset before its fit", None),
    "wall_align_axis_gain": (WallAlignConfig.axis_gain, "wall alignment: a kept lock moves along its optical axis by "
                                                        "this share of the re-detection's offset along it, where the "
                                                        "re-detection lies in the same tube (0: off)", (0.0, 1.0)),
    "threads": (2, "onnxruntime intra-op threads", (1, 64)),
    "qos_reliability": ("best_effort", "image subscription reliability: best_effort (sensor data) or reliable", None),
    "qos_depth": (5, "image subscription queue depth", (1, 1000)),
    "frame_queue": (1, "frames waiting for the model: 1 = always the newest (live video; an older one is dropped), "
                       "more = every frame in order while the node catches up (bag replay, offline runs; "
                       "each waiting frame holds its image in memory)", (1, 1000)),
    "path_length": (1000, "poses kept in the published path", (1, 100000)),
    "path_rate_hz": (2.0, "how often the path is published, by image stamps (Hz; the camera's rate or more = "
                          "with every pose); rclpy converts a long path pose by pose, slower than a model step", (0.01, 1000.0)),
    "publish_tf": (False, "also broadcast frame_id -> the camera frame (camera_frame_id) on /tf (needs tf2_ros)", None),
    "diagnostics_period_s": (1.0, "how often /diagnostics is published (s)", (0.05, 60.0)),
}


def camera_frame(camera_frame_id: str, image_frame_id: str) -> str:
    """The frame the pose is of (TF child): the parameter when set, else the image's own frame, so that the
    camera's frame in the TF tree is the one its images (and camera_info) are stamped with."""
    return camera_frame_id or image_frame_id or FALLBACK_CAMERA_FRAME


def _descriptor(name: str, default, description: str, rng):
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    # Read once at start-up: `ros2 param set` is refused rather than accepted and ignored.
    d = ParameterDescriptor(name=name, description=description, read_only=True)
    if rng is not None and isinstance(default, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(rng[0]), to_value=float(rng[1]), step=0.0)]
    elif rng is not None and isinstance(default, int) and not isinstance(default, bool):
        d.integer_range = [IntegerRange(from_value=int(rng[0]), to_value=int(rng[1]), step=1)]
    return d


class Stats:
    """Rate, latency and counts over a sliding window, for /diagnostics and the demo's live line."""

    def __init__(self, window: int = 120):
        self.done = collections.deque(maxlen=window)       # wall times of published poses
        self.latency_ms = collections.deque(maxlen=window)  # receipt -> publish
        self.frames = self.drops = self.bad = self.resets = 0
        self.other_input = 0   # frames ignored from the input not taken (image_transport:=auto)
        self.lost = 0          # image messages DDS reports lost on the way (never received)

    def rate_hz(self) -> float:
        if len(self.done) < 2 or time.monotonic() - self.done[-1] > 2.0:
            return 0.0
        return (len(self.done) - 1) / max(1e-9, self.done[-1] - self.done[0])


def _load_node_class():
    from rclpy.node import Node

    class LocalizerNode(Node):
        def __init__(self, **kwargs):
            super().__init__(NODE_NAME, **kwargs)
            for name, (default, desc, rng) in PARAMS.items():
                self._declare(name, default, desc, rng)
            p = {name: self.get_parameter(name).value for name in PARAMS}
            self.p = p
            self.loc = self._load_localizer(p)
            self.input_size = self.loc.input_size
            # The first onnxruntime run allocates and is slow: do it now, not on the first camera frame.
            self.loc.step(np.zeros((*self.input_size, 3), np.uint8))
            self.loc.reset()
            self.stats = Stats()
            self._lock = threading.Condition()
            # (msg, receipt monotonic time) of the unprocessed frames, oldest first
            self._pending: collections.deque = collections.deque()
            self._queue_len = int(p["frame_queue"])
            self._reset_requested = False
            self._initial_pose = None   # (T mm [4, 4], covariance mm^2 / rad^2 [6, 6] or None) for the worker
            self._last_stamp: int | None = None
            self._running = True
            self._warned_info = False
            self._path = collections.deque(maxlen=int(p["path_length"]))
            # the input frames are taken from (auto: the first to deliver), and when it last delivered
            self._source = None if p["image_transport"] == "auto" else p["image_transport"]
            self._source_t = 0.0
            self._warned_zero_stamp = False
            self._warned_lost = False
            self._path_period_ns = round(1e9 / float(p["path_rate_hz"]))
            self._path_stamp: int | None = None   # image stamp of the last published path
            self._mode, self._tau, self._branch = "-", float(p["fusion_base_mm"]), None
            self._aligned, self._wall_rms = "-", float("nan")
            self._sigma_mm = float("nan")   # the last pose's position sigma per axis (covariance)
            self._create_io(p)
            self._worker = threading.Thread(target=self._work, name="gabl-inference", daemon=True)
            self._worker.start()
            h, w = self.input_size
            topics = {"auto": f"{p['image_topic']} or {p['compressed_topic']}", "raw": p["image_topic"],
                      "compressed": p["compressed_topic"]}[p["image_transport"]]
            self.get_logger().info(
                f"localizing on {topics} with model "
                f"{self.loc.info.preset} ({w}x{h}), prior {p['prior']} ({self.loc.bundle.num_anchors} anchors); "
                f"poses on {p['pose_topic']} in frame '{p['frame_id']}'; {self.loc.depth_match_status()}; "
                f"{self.loc.wall_align_status()}")

        # --- setup ---------------------------------------------------------------------
        def _declare(self, name: str, default, desc: str, rng) -> None:
            """declare_parameter; a value out of range or of the wrong type -> GablError naming the fix."""
            from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
            try:
                self.declare_parameter(name, default, _descriptor(name, default, desc, rng))
            except InvalidParameterValueException:
                raise GablError(f"parameter '{name}' is out of its range [{rng[0]}, {rng[1]}]",
                                f"pass a value in that range ({desc}; default {default})") from None
            except InvalidParameterTypeException:
                raise GablError(f"parameter '{name}' must be of type {type(default).__name__}",
                                f"pass e.g. -p {name}:={str(default).lower() if isinstance(default, bool) else default!r}") from None

        def _load_localizer(self, p):
            from gabl_core.errors import ModelError
            from gabl_core.prior.bundle import PriorBundle
            from gabl_core.runtime.onnx_model import EXPORT_FIX
            if not p["prior"]:
                raise GablError("the parameter 'prior' is required (the patient's prior bundle)",
                                "run `ros2 run gabl_ros localizer --ros-args -p prior:=PRIOR.npz` "
                                "(build one with `gabl prior build AIRWAY --out PRIOR.npz`)")
            if p["qos_reliability"] not in ("best_effort", "reliable"):
                raise GablError(f"qos_reliability is {p['qos_reliability']!r}", "set it to best_effort or reliable")
            if p["image_transport"] not in TRANSPORTS:
                raise GablError(f"image_transport is {p['image_transport']!r}", f"set it to {', '.join(TRANSPORTS)}")
            bundle = PriorBundle.load(p["prior"])
            try:
                return self._localizer(p, bundle)
            except ModelError as e:   # its fix names `gabl`'s --model; a node takes -p model:=
                if e.fix != EXPORT_FIX:
                    raise
                raise ModelError(e.problem, "export one with `gabl export CHECKPOINT --out MODEL_DIR` and pass "
                                            "-p model:=MODEL_DIR (the folder of both graphs; '' = the shipped "
                                            "model)") from None

        def _localizer(self, p, bundle):
            from gabl_core.runtime import Localizer
            return Localizer(p["model"] or None, bundle, threads=int(p["threads"]),
                             fusion=FusionConfig(base_mm=float(p["fusion_base_mm"]),
                                                 slope_mm=float(p["fusion_slope_mm"])),
                             anchor_filter=AnchorFilterConfig(enabled=bool(p["anchor_filter"]),
                                                              sigma_mm=float(p["anchor_filter_sigma_mm"]),
                                                              jump_prob=float(p["anchor_filter_jump_prob"])),
                             covariance=CovarianceConfig(spread=bool(p["covariance_spread"]),
                                                         translation_scale=float(p["covariance_translation_scale"]),
                                                         rotation_scale=float(p["covariance_rotation_scale"])),
                             photometric=PhotometricConfig(weight=float(p["photometric_weight"]),
                                                           roll=bool(p["photometric_roll"])),
                             depth_match=DepthMatchConfig(tau=float(p["depth_match_tau"]),
                                                          roll=bool(p["depth_match_roll"]),
                                                          views_only=bool(p["depth_match_views_only"]),
                                                          offset_invariance=float(p["depth_match_offset_invariance"])),
                             wall_align=WallAlignConfig(enabled=bool(p["wall_align"]),
                                                        switch_margin_mm=float(p["wall_align_switch_margin_mm"]),
                                                        max_depth_mm=float(p["wall_align_max_depth_mm"]),
                                                        predict_motion=bool(p["wall_align_predict_motion"]),
                                                        axis_gain=float(p["wall_align_axis_gain"])))

        def _create_io(self, p):
            from diagnostic_msgs.msg import DiagnosticArray
            from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
            from nav_msgs.msg import Path as PathMsg
            from sensor_msgs.msg import CameraInfo, CompressedImage, Image
            from std_msgs.msg import String
            from std_srvs.srv import Trigger
            from visualization_msgs.msg import Marker, MarkerArray

            image_qos = cv.qos(p["qos_reliability"], int(p["qos_depth"]))
            self._inputs = {"raw": p["image_topic"], "compressed": p["compressed_topic"]}
            if p["image_transport"] != "compressed":
                self._subscribe_images(Image, p["image_topic"], "raw", image_qos)
            if p["image_transport"] != "raw":
                self._subscribe_images(CompressedImage, p["compressed_topic"], "compressed", image_qos)
            self.create_subscription(CameraInfo, p["camera_info_topic"], self._on_info, cv.qos("best_effort", 1))
            if p["initial_pose_topic"]:
                self.create_subscription(PoseWithCovarianceStamped, p["initial_pose_topic"], self._on_initial_pose,
                                         cv.qos("reliable", 1))
            # Deep enough that a slow reliable subscriber does not lose poses to KEEP_LAST overwrites.
            out = cv.qos("reliable", 100)
            self.pub_pose = self.create_publisher(PoseStamped, p["pose_topic"], out)
            self.pub_cov = self.create_publisher(PoseWithCovarianceStamped, p["pose_covariance_topic"], out)
            self.pub_path = self.create_publisher(PathMsg, p["path_topic"], out)
            self.pub_branch = self.create_publisher(String, p["branch_topic"], out)
            self.pub_diag = self.create_publisher(DiagnosticArray, p["diagnostics_topic"], out)
            latched = cv.qos("reliable", 1, "transient_local")
            self.pub_markers = self.create_publisher(MarkerArray, p["markers_topic"], latched)
            self.pub_branch_marker = self.create_publisher(Marker, p["branch_marker_topic"], latched)
            self.create_service(Trigger, "~/reset", self._on_reset)
            self.create_timer(float(p["diagnostics_period_s"]), self._publish_diagnostics)
            self.tf = None
            if p["publish_tf"]:
                try:
                    from tf2_ros import TransformBroadcaster
                    self.tf = TransformBroadcaster(self)
                except ImportError:
                    self.get_logger().warning("publish_tf is set but tf2_ros is not importable (it comes with a "
                                              "system ROS install); not publishing TF")
            self.pub_markers.publish(cv.prior_markers(self.loc.bundle, p["frame_id"]))
            self._publish_branch_marker()

        def _subscribe_images(self, msg_type, topic: str, source: str, qos) -> None:
            """An image subscription ("raw" | "compressed") that also counts the messages DDS reports lost."""
            from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
            on_image, on_lost = (lambda m: self._on_image(m, source)), (lambda st: self._on_lost(st, source))
            try:
                self.create_subscription(msg_type, topic, on_image, qos,
                                         event_callbacks=SubscriptionEventCallbacks(message_lost=on_lost))
            except UnsupportedEventTypeError:   # an RMW without the event: no count, the images still come
                self.create_subscription(msg_type, topic, on_image, qos)

        # --- callbacks: store only -----------------------------------------------------------
        def _on_lost(self, status, source: str) -> None:
            self._count_lost(int(status.total_count_change), source)

        def _count_lost(self, count: int, source: str) -> None:
            """count image messages DDS reports lost on input source ("raw" | "compressed")."""
            with self._lock:
                if self._source not in (None, source):   # the input not taken (image_transport:=auto)
                    return
                self.stats.lost += count
                lost, sent = self.stats.lost, self.stats.lost + self.stats.frames
                if self._warned_lost or lost < LOST_WARN_MIN:
                    return
                self._warned_lost = True
            self.get_logger().warning(
                f"{lost} of {sent} image messages were lost on the way to the node (DDS): large frames under "
                f"best-effort QoS lose UDP fragments. Fix: set FASTRTPS_DEFAULT_PROFILES_FILE to "
                f"{shared_config('fastdds_large_images.xml') or 'config/fastdds_large_images.xml'} for the camera driver and the node (shared "
                f"memory for large frames), or use reliable QoS on both (-p qos_reliability:=reliable)")

        def _on_image(self, msg, source: str) -> None:
            now = time.monotonic()
            with self._lock:
                if source != self._source:   # only under image_transport:=auto
                    if self._source is not None and now - self._source_t < AUTO_SWITCH_S:
                        self.stats.other_input += 1   # the same frames again, from the other input
                        return
                    self.get_logger().info(f"taking images from {self._inputs[source]}"
                                           + (f" ({self._inputs[self._source]} went silent)" if self._source else ""))
                    self._source = source
                self._source_t = now
                self.stats.frames += 1
                if len(self._pending) >= self._queue_len:
                    self._pending.popleft()
                    self.stats.drops += 1   # the worker is behind: the oldest frame is never processed
                self._pending.append((msg, time.monotonic()))
                self._lock.notify()

        def _on_info(self, msg) -> None:
            if self._warned_info:
                return
            K = cv.intrinsics_of(msg)
            if K is None:
                return
            from gabl_core.camera import Intrinsics
            # The node centre-crops the largest square and resizes it to the model input.
            s = min(K.width, K.height)
            x0, y0 = (K.width - s) // 2, (K.height - s) // 2
            seen = Intrinsics(s, s, K.fx, K.fy, K.cx - x0, K.cy - y0).scaled(self.input_size[1], self.input_size[0])
            if not seen.close_to(self.loc.intrinsics, rel=0.03):
                self._warned_info = True
                self.get_logger().warning(
                    f"camera_info intrinsics {K} (after crop and resize: {seen}) differ from the model's "
                    f"{self.loc.intrinsics}; poses will be less accurate. Calibrate the scope or use a model "
                    f"trained for this camera")

        def _on_initial_pose(self, msg) -> None:
            """Kept for the worker, which gives it to the Localizer before its next frame (Localizer.set_pose)."""
            fid = self.p["frame_id"]
            if msg.header.frame_id not in ("", fid):
                self.get_logger().warning(f"ignoring an initial pose in frame '{msg.header.frame_id}': poses are in "
                                          f"'{fid}'. Fix: publish it in frame '{fid}' (RViz: Fixed Frame '{fid}')")
                return
            from bags.io import pose_from_msg_m_to_mm
            try:
                T = pose_from_msg_m_to_mm(msg.pose.pose)
            except ValueError as e:   # a zero or non-finite quaternion (scipy normalises any other)
                self.get_logger().warning(f"ignoring an initial pose: {str(e).rstrip('.')}. Fix: send a unit "
                                          f"quaternion")
                return
            cov = np.asarray(msg.pose.covariance, np.float64).reshape(6, 6)
            with self._lock:   # a ~/reset before the next frame runs first, then this pose
                self._initial_pose = (T, cv.covariance_to_mm(cov) if np.any(cov) else None)
            self.get_logger().info("initial pose received: taken before the next frame")

        def _on_reset(self, request, response):
            with self._lock:
                self._reset_requested = True
            response.success, response.message = True, "state reset: causal history cleared, fusion threshold at base"
            return response

        # --- the worker ------------------------------------------------------------------
        def _work(self) -> None:
            from gabl_core.runtime import ImageError, prepare_image
            while True:
                with self._lock:
                    while self._running and not self._pending:
                        self._lock.wait(0.5)
                    if not self._running:
                        return
                    msg, t_recv = self._pending.popleft()
                    reset, self._reset_requested = self._reset_requested, False
                    given, self._initial_pose = self._initial_pose, None
                stamp = cv.stamp_to_ns(msg.header.stamp)
                if stamp == 0:   # a driver that does not stamp: outputs, path and TF need a time
                    stamp = self.get_clock().now().nanoseconds
                    if not self._warned_zero_stamp:
                        self._warned_zero_stamp = True
                        self.get_logger().warning("images arrive with a zero header stamp: stamping them on "
                                                  "receipt; set the camera driver to stamp its frames")
                if reset or (self._last_stamp is not None and stamp < self._last_stamp):
                    self._reset(("time jumped back" if not reset else "~/reset called"))
                if given is not None:
                    self._set_pose(*given)
                try:
                    rgb = prepare_image(cv.image_to_rgb(msg), self.input_size)
                    res = self.loc.step(rgb)
                except ImageError as e:
                    self.stats.bad += 1
                    self.get_logger().warning(f"skipping a bad frame: {e}", throttle_duration_sec=2.0)
                    continue
                except Exception as e:  # noqa: BLE001 - one bad step must not end the node
                    self.stats.bad += 1
                    self.get_logger().error(f"skipping a frame: {type(e).__name__}: {e}", throttle_duration_sec=2.0)
                    continue
                self._last_stamp = stamp
                try:
                    self._publish(res, stamp, msg.header.frame_id)
                except Exception as e:  # noqa: BLE001 - at shutdown the context goes first; else log and go on
                    if not self.context.ok():
                        return
                    self.get_logger().error(f"publishing failed: {type(e).__name__}: {e}", throttle_duration_sec=2.0)
                    continue
                self.stats.done.append(time.monotonic())
                self.stats.latency_ms.append(1e3 * (time.monotonic() - t_recv))

        def _set_pose(self, T: np.ndarray, cov: np.ndarray | None) -> None:
            from gabl_core.errors import GablError
            try:
                self.loc.set_pose(T, cov)
            except GablError as e:
                self.get_logger().warning(f"ignoring an initial pose: {e}")
                return
            self.get_logger().info(f"tracking from the initial pose at {np.round(T[:3, 3], 1).tolist()} mm")

        def _reset(self, why: str) -> None:
            self.loc.reset()
            self._path.clear()
            self._path_stamp = None
            self._last_stamp = None
            self.stats.resets += 1
            self.get_logger().info(f"state reset ({why})")

        def _publish(self, res, stamp: int, image_frame_id: str) -> None:
            from nav_msgs.msg import Path as PathMsg
            from std_msgs.msg import String
            fid = self.p["frame_id"]
            pose = cv.pose_stamped(res.T_ct_cam, stamp, fid)
            self.pub_pose.publish(pose)
            self.pub_cov.publish(cv.pose_with_covariance(res.T_ct_cam, res.covariance, stamp, fid))
            self._path.append(pose)
            # Not with every pose: converting a long path costs more than the model's step (PARAMS).
            if self._path_stamp is None or stamp - self._path_stamp >= self._path_period_ns:
                self._path_stamp = stamp
                if self.pub_path.get_subscription_count() > 0:
                    path = PathMsg(poses=list(self._path))
                    path.header = pose.header
                    self.pub_path.publish(path)
            self.pub_branch.publish(String(data=res.branch_name))
            if self.tf is not None:
                child = camera_frame(self.p["camera_frame_id"], image_frame_id)
                self.tf.sendTransform(cv.transform_stamped(res.T_ct_cam, stamp, fid, child))
            self._mode, self._tau = res.mode, res.threshold_mm
            self._aligned, self._wall_rms = res.aligned, res.wall_rms_mm
            self._sigma_mm = float(np.sqrt(np.trace(res.covariance[:3, :3]) / 3.0))
            if res.branch != self._branch:
                self._branch = res.branch
                self._publish_branch_marker()

        def _publish_branch_marker(self) -> None:
            self.pub_branch_marker.publish(cv.branch_marker(self.loc.bundle, self.p["frame_id"], self._branch))

        def _publish_diagnostics(self) -> None:
            from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
            s = self.stats
            lat = np.asarray(s.latency_ms) if s.latency_ms else np.zeros(1)
            rate = s.rate_hz()
            st = DiagnosticStatus(name="gabl_ros: localizer", hardware_id=self.loc.info.model_hash)
            st.level = DiagnosticStatus.OK if rate > 0 else DiagnosticStatus.WARN
            st.message = f"{rate:.1f} Hz, {self._mode}" if rate > 0 else "no frames"
            values = {"rate_hz": f"{rate:.2f}", "latency_ms_p50": f"{np.percentile(lat, 50):.2f}",
                      "latency_ms_p99": f"{np.percentile(lat, 99):.2f}", "frames": s.frames, "drops": s.drops,
                      "bad_frames": s.bad, "resets": s.resets, "other_input_frames": s.other_input,
                      "lost_in_transport": s.lost,
                      "mode": self._mode,
                      "threshold_mm": f"{self._tau:.2f}",
                      # which pose the wall alignment output (detect / previous / off) and its fit to the wall
                      "wall_aligned": self._aligned,
                      "wall_rms_mm": f"{self._wall_rms:.2f}",
                      # the last pose's RMS sigma over x, y, z, sqrt(trace / 3) of its covariance (mm): large
                      # when the anchor belief is split between branches
                      "position_sigma_mm": f"{self._sigma_mm:.2f}",
                      "branch": "" if self._branch is None else str(self._branch)}
            st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
            arr = DiagnosticArray(status=[st])
            arr.header.stamp = self.get_clock().now().to_msg()
            self.pub_diag.publish(arr)

        def destroy_node(self):
            with self._lock:
                self._running = False
                self._lock.notify_all()
            if self._worker.is_alive():
                self._worker.join(timeout=5.0)
            return super().destroy_node()

    return LocalizerNode


def shared_config(name: str) -> Path | None:
    """config/NAME: in the installed share/gabl_ros/config when colcon-installed, else in the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory
        f = Path(get_package_share_directory("gabl_ros")) / "config" / name
        if f.is_file():
            return f
    except (ImportError, LookupError, OSError):   # no ament index (not colcon-installed): the source tree
        pass
    f = Path(__file__).resolve().parents[1] / "config" / name
    return f if f.is_file() else None


def default_params_file() -> Path | None:
    """config/localizer.yaml (shared_config)."""
    return shared_config("localizer.yaml")


def with_default_params(args: list[str]) -> list[str]:
    """Put the default params file first, so that the user's --params-file / -p override it (rcl applies
    parameter files and -p overrides in order, later ones winning)."""
    f = default_params_file()
    if f is None:
        return args
    return [args[0], "--ros-args", "--params-file", str(f), *args[1:]]


def non_ros_args(args: list[str]) -> list[str]:
    """The arguments outside `--ros-args ... [--]` (args without argv[0]): rcl refuses none of them, but
    with_default_params would put them inside its --ros-args, where rclpy raises UnknownROSArgsError."""
    out, in_ros = [], False
    for a in args:
        if a == "--ros-args":
            in_ros = True
        elif a == "--" and in_ros:
            in_ros = False
        elif not in_ros:
            out.append(a)
    return out


def usage() -> str:
    """`localizer --help`: what the node does, how to set its parameters, each one with its default."""
    import textwrap
    f = default_params_file()
    lines = [
        "usage: localizer [-h] [--ros-args -p NAME:=VALUE ... [--params-file FILE]]",
        "       ros2 run gabl_ros localizer --ros-args -p prior:=PRIOR.npz [-p model:=MODEL_DIR]",
        "",
        "Bronchoscope video in (sensor_msgs/Image or CompressedImage), the camera's 6-DoF pose in the CT frame",
        "out (PoseStamped in metres, with covariance, path, branch, diagnostics), in real time.",
        "",
        f"Parameters are read at start-up from {f or 'config/localizer.yaml'}; set one with",
        "`--ros-args -p NAME:=VALUE` (it overrides that file) or a whole file with `--ros-args --params-file FILE`.",
        "They are read-only while the node runs. The node's service: ~/reset (std_srvs/Trigger).",
        "",
        "parameters (default, range):",
    ]
    for name, (default, desc, rng) in PARAMS.items():
        shown = str(default).lower() if isinstance(default, bool) else repr(default) if isinstance(default, str) else default
        head = f"  {name} = {shown}" + (f"  [{rng[0]}, {rng[1]}]" if rng else "")
        lines.append(head)
        lines += textwrap.wrap(desc, 96, initial_indent="      ", subsequent_indent="      ")
    lines += ["", "options:", "  -h, --help   show this help and exit"]
    return "\n".join(lines)


def main(args: list[str] | None = None) -> int:
    import faulthandler

    args = list(sys.argv if args is None else args)
    own = non_ros_args(args[1:])
    if any(a in ("-h", "--help") for a in own):
        print(usage())
        return 0
    if own:
        print(f"localizer: error: unrecognized arguments: {' '.join(own)}. Fix: the node takes ROS arguments "
              "only: --ros-args -p NAME:=VALUE (localizer --help lists the parameters)", file=sys.stderr)
        return 2
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    # A crash inside a native library (DDS, onnxruntime) then prints every thread's Python stack.
    faulthandler.enable()
    rclpy.init(args=with_default_params(args))
    # Our own executor, not rclpy's global one, so that it is shut down here, in order, before the
    # node is destroyed (CI once saw a SIGSEGV on exit after Ctrl-C with the global executor).
    executor = SingleThreadedExecutor()
    node = None
    try:
        node = _load_node_class()()
        executor.add_node(node)
        executor.spin()
    except GablError as e:
        print(f"localizer: error: {e}", file=sys.stderr, flush=True)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
