"""ROS messages <-> numpy, and the QoS/type helpers the nodes share. Millimetres inside, metres here.

Image decoding itself is gabl_core.runtime.preprocess (one decoder for the node and the tools).
"""
from __future__ import annotations

import importlib
from typing import Any

import numpy as np

# One mm -> m pose conversion and one stamp -> ns for bags and nodes (stamp_to_ns re-exported here).
from bags.io import MM_PER_M, pose_msg_fields_mm_to_m, stamp_to_ns  # noqa: F401
from gabl_core.runtime.preprocess import decode_compressed, decode_raw

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")

# Types of the topics this package uses, so `record` can subscribe before a publisher exists.
KNOWN_TOPIC_TYPES: dict[str, str] = {
    "/bronchoscope/image_raw": "sensor_msgs/msg/Image",
    "/bronchoscope/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
    "/bronchoscope/camera_info": "sensor_msgs/msg/CameraInfo",
    "/bronchoscope/pose": "geometry_msgs/msg/PoseStamped",
    "/bronchoscope/pose_gt": "geometry_msgs/msg/PoseStamped",
    "/bronchoscope/pose_with_covariance": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "/bronchoscope/path": "nav_msgs/msg/Path",
    "/bronchoscope/branch": "std_msgs/msg/String",
    "/bronchoscope/markers": "visualization_msgs/msg/MarkerArray",
    "/bronchoscope/branch_marker": "visualization_msgs/msg/Marker",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}


def msg_class(msgtype: str):
    """'pkg/msg/Name' (or 'pkg/Name') -> the rclpy message class."""
    parts = msgtype.split("/")
    pkg, name = parts[0], parts[-1]
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def qos(reliability: str = "reliable", depth: int = 10, durability: str = "volatile"):
    """A KEEP_LAST QoS profile from names: reliability 'reliable' | 'best_effort',
    durability 'volatile' | 'transient_local'."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    rel = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
    dur = {"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}
    if reliability not in rel or durability not in dur:
        raise ValueError(f"QoS reliability must be one of {list(rel)} and durability one of {list(dur)}, "
                         f"got {reliability!r}, {durability!r}")
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=rel[reliability], durability=dur[durability])


# --- time -----------------------------------------------------------------------------
def ns_to_stamp(ns: int):
    from builtin_interfaces.msg import Time
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


# --- images ---------------------------------------------------------------------------
def image_to_rgb(msg: Any) -> np.ndarray:
    """sensor_msgs/Image or CompressedImage -> [H, W, 3] uint8 RGB (raises ImageError on bad frames)."""
    if hasattr(msg, "encoding"):
        return decode_raw(msg.data, msg.height, msg.width, msg.encoding, msg.step)
    return decode_compressed(msg.data, msg.format)


def rgb_to_image(rgb: np.ndarray, stamp_ns: int, frame_id: str):
    """[H, W, 3] uint8 -> sensor_msgs/Image rgb8."""
    from sensor_msgs.msg import Image
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    msg = Image(height=rgb.shape[0], width=rgb.shape[1], encoding="rgb8", is_bigendian=0, step=rgb.shape[1] * 3)
    msg.header.stamp, msg.header.frame_id = ns_to_stamp(stamp_ns), frame_id
    msg.data = rgb.tobytes()
    return msg


def intrinsics_of(info: Any):
    """sensor_msgs/CameraInfo -> gabl_core.camera.Intrinsics (or None when K is unset)."""
    from gabl_core.camera import Intrinsics
    k = np.asarray(info.k, dtype=np.float64)
    if k.size != 9 or k[0] <= 0 or k[4] <= 0 or info.width == 0 or info.height == 0:
        return None
    return Intrinsics(int(info.width), int(info.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]))


# --- poses ----------------------------------------------------------------------------
def pose_msg(T_mm: np.ndarray):
    """T: [4, 4] mm -> geometry_msgs/Pose in metres."""
    from geometry_msgs.msg import Pose
    t, q = pose_msg_fields_mm_to_m(T_mm)
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in t)
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in q)
    return p


def pose_stamped(T_mm: np.ndarray, stamp_ns: int, frame_id: str):
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped(pose=pose_msg(T_mm))
    msg.header.stamp, msg.header.frame_id = ns_to_stamp(stamp_ns), frame_id
    return msg


def _scale_translation(cov: np.ndarray, factor: float) -> np.ndarray:
    """cov: [6, 6] over (x y z rx ry rz) -> the same with lengths multiplied by factor (mm -> m: 1e-3): the
    translation block by factor^2, the cross terms by factor."""
    s = np.array([factor] * 3 + [1.0] * 3)
    return np.asarray(cov, dtype=np.float64) * s[:, None] * s[None, :]


def covariance_to_si(cov_mm: np.ndarray) -> np.ndarray:
    """cov: [6, 6] over (x y z rx ry rz) in mm^2 / mm*rad / rad^2 -> m^2 / m*rad / rad^2."""
    return _scale_translation(cov_mm, 1 / MM_PER_M)


def covariance_to_mm(cov_si: np.ndarray) -> np.ndarray:
    """covariance_to_si's inverse: m^2 / m*rad / rad^2 -> mm^2 / mm*rad / rad^2."""
    return _scale_translation(cov_si, MM_PER_M)


def pose_with_covariance(T_mm: np.ndarray, cov_mm: np.ndarray, stamp_ns: int, frame_id: str):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    msg = PoseWithCovarianceStamped()
    msg.header.stamp, msg.header.frame_id = ns_to_stamp(stamp_ns), frame_id
    msg.pose.pose = pose_msg(T_mm)
    msg.pose.covariance = [float(v) for v in covariance_to_si(cov_mm).reshape(-1)]
    return msg


def transform_stamped(T_mm: np.ndarray, stamp_ns: int, parent: str, child: str):
    from geometry_msgs.msg import TransformStamped
    p = pose_msg(T_mm)
    msg = TransformStamped()
    msg.header.stamp, msg.header.frame_id, msg.child_frame_id = ns_to_stamp(stamp_ns), parent, child
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (
        p.position.x, p.position.y, p.position.z)
    msg.transform.rotation = p.orientation
    return msg


# --- markers --------------------------------------------------------------------------
def _point(xyz_mm):
    from geometry_msgs.msg import Point
    x, y, z = (float(v) / MM_PER_M for v in xyz_mm)
    return Point(x=x, y=y, z=z)


def _color(r, g, b, a=1.0):
    from std_msgs.msg import ColorRGBA
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


def _marker(ns: str, mtype: int, scale: float, color, frame_id: str):
    from visualization_msgs.msg import Marker
    m = Marker(ns=ns, id=0, type=mtype, action=Marker.ADD)
    m.header.frame_id = frame_id
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = float(scale)
    m.color = color
    return m


def prior_markers(bundle, frame_id: str):
    """The centerline tree (lines) and the anchors (spheres) of a PriorBundle -> visualization_msgs/MarkerArray
    in metres. Built and published once: rclpy converts their thousands of points one by one."""
    from visualization_msgs.msg import Marker, MarkerArray
    tree = bundle.tree
    lines = _marker("centerline", Marker.LINE_LIST, 0.0008, _color(0.2, 0.6, 1.0), frame_id)
    lines.points = [_point(tree.points[i]) for e in tree.edges for i in e]
    anchors = _marker("anchors", Marker.SPHERE_LIST, 0.0015, _color(1.0, 0.6, 0.1), frame_id)
    anchors.points = [_point(p) for p in bundle.anchor_positions]
    return MarkerArray(markers=[lines, anchors])


def branch_marker(bundle, frame_id: str, branch: int | None):
    """The current branch's centerline (thick line; DELETE when there is none) -> visualization_msgs/Marker."""
    from visualization_msgs.msg import Marker
    tree = bundle.tree
    m = _marker("current_branch", Marker.LINE_STRIP, 0.0025, _color(0.1, 1.0, 0.3), frame_id)
    if branch is not None and 0 <= branch < len(tree.branches):
        m.points = [_point(tree.points[n]) for n in tree.branches[branch].nodes]
    else:
        m.action = Marker.DELETE
    return m
