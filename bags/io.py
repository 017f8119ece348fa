"""rosbag2 MCAP in and out (rosbags, Jazzy typestore): the one place bags are written and read.

A bag is a rosbag2 folder (`metadata.yaml` + `NAME.mcap`); readers also take the `.mcap` file
itself. Internal poses are mm; the messages in bags are metres (REP-103), converted here.
Log time of every message written by the helpers = its header stamp, so replaying by log time
reproduces the camera timing.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from gabl_core.camera import Intrinsics
from gabl_core.errors import GablError
from gabl_core.geometry import pose_from_quat_xyzw, pose_to_quat_xyzw

MM_PER_M = 1000.0
BAG_VERSION = 9

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE = "geometry_msgs/msg/PoseStamped"


class BagError(GablError):
    """A bag is missing, unreadable, or lacks what was asked for."""


_TYPESTORE = None


def typestore():
    """The ROS 2 Jazzy typestore (built once)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def _header(stamp_ns: int, frame_id: str):
    ts = typestore()
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id)


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (rosbags or rclpy) -> int ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_ns_of(msg: Any) -> int:
    """header.stamp of a message (rosbags or rclpy) -> int ns."""
    return stamp_to_ns(msg.header.stamp)


def pose_msg_fields_mm_to_m(T_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T: [4, 4] mm -> (position [3] metres, orientation xyzw [4] with w >= 0)."""
    t, q = pose_to_quat_xyzw(np.asarray(T_mm, dtype=np.float64))
    return t / MM_PER_M, q


def pose_from_msg_m_to_mm(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose (metres) -> T: [4, 4] mm."""
    p, o = pose.position, pose.orientation
    return pose_from_quat_xyzw(np.array([p.x, p.y, p.z]) * MM_PER_M, np.array([o.x, o.y, o.z, o.w]))


def _check_replaceable(path: Path) -> None:
    """--overwrite replaces a bag, never another folder: one holding only metadata.yaml and *.mcap."""
    extra = ([] if not path.is_dir() else
             [p.name for p in path.iterdir() if p.name != "metadata.yaml" and p.suffix != ".mcap"])
    if not path.is_dir() or extra:
        what = "is not a folder" if not path.is_dir() else f"holds {', '.join(sorted(extra)[:3])}"
        raise BagError(f"{path} {what}: not a rosbag2 bag, so --overwrite will not delete it",
                       "choose another output path")


class BagWriter:
    """Write a rosbag2 MCAP atomically: the bag is built in a hidden staging folder beside `path`
    and renamed to `path` on a clean close, so a half-written bag never looks whole.

        with BagWriter("out_bag") as bag:
            bag.write_image("/bronchoscope/image_raw", stamp_ns, rgb, "camera")
    """

    def __init__(self, path: str | os.PathLike, overwrite: bool = False):
        self.path = Path(path)
        if self.path.suffix == ".mcap":
            raise BagError(f"{self.path}: a rosbag2 bag is a folder, not a .mcap file",
                           f"pass the folder name, e.g. {self.path.with_suffix('')}")
        if self.path.exists() and not overwrite:
            raise BagError(f"bag {self.path} exists", "pass --overwrite to replace it, or choose another path")
        if self.path.exists() and overwrite:
            _check_replaceable(self.path)
        self.overwrite = overwrite
        self._staging = self.path.parent / f".{self.path.name}.partial-{os.getpid()}-{id(self):x}"
        self._writer = None
        self._connections: dict[str, Any] = {}
        self.count = 0

    # --- lifecycle ---------------------------------------------------------------
    def open(self) -> "BagWriter":
        from rosbags.rosbag2 import StoragePlugin, Writer
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self._staging.exists():
                shutil.rmtree(self._staging)
            self._staging.mkdir()
        except OSError as e:
            raise BagError(f"cannot write to {self.path.parent} ({e.strerror})",
                           "choose a writable output location") from None
        # The inner folder has the final name, so the .mcap inside is NAME.mcap after the rename.
        self._writer = Writer(self._staging / self.path.name, version=BAG_VERSION,
                              storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        return self

    def close(self) -> Path:
        """Finish the bag and move it into place. Returns its path."""
        if self._writer is None:
            return self.path
        self._writer.close()
        self._writer = None
        if self.path.exists():
            if not self.overwrite:
                self.abort()
                raise BagError(f"bag {self.path} appeared while writing", "choose another path")
            _check_replaceable(self.path)
            shutil.rmtree(self.path)
        os.replace(self._staging / self.path.name, self.path)
        shutil.rmtree(self._staging, ignore_errors=True)
        return self.path

    def abort(self) -> None:
        """Drop everything written so far."""
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - the bag is discarded anyway
                pass
            self._writer = None
        shutil.rmtree(self._staging, ignore_errors=True)

    def __enter__(self) -> "BagWriter":
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # --- writing -------------------------------------------------------------------
    def write(self, topic: str, msgtype: str, msg: Any, stamp_ns: int) -> None:
        """Serialise a rosbags message of `msgtype` and write it at log time `stamp_ns`."""
        if self._writer is None:
            raise BagError("BagWriter is not open", "use it as a context manager: `with BagWriter(path) as bag:`")
        ts = typestore()
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=ts)
        elif conn.msgtype != msgtype:
            raise BagError(f"topic {topic} already has type {conn.msgtype}, not {msgtype}",
                           "write each type on its own topic")
        self._writer.write(conn, int(stamp_ns), ts.serialize_cdr(msg, msgtype))
        self.count += 1

    def write_raw(self, topic: str, msgtype: str, data: bytes, stamp_ns: int, latched: bool = False) -> None:
        """Write an already CDR-serialised message (what rclpy hands a raw subscription). latched: its
        publishers offer transient_local durability, kept in the bag's metadata for replay (at the topic's
        first message)."""
        if self._writer is None:
            raise BagError("BagWriter is not open", "use it as a context manager")
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=typestore(), offered_qos_profiles=[_offered_qos(latched)])
        self._writer.write(conn, int(stamp_ns), bytes(data))
        self.count += 1

    def write_image(self, topic: str, stamp_ns: int, rgb: np.ndarray, frame_id: str) -> None:
        """rgb: [H, W, 3] uint8 (rgb8) or [H, W] uint8 (mono8)."""
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if rgb.ndim == 3 and rgb.shape[2] == 3:
            encoding = "rgb8"
        elif rgb.ndim == 2:
            encoding = "mono8"
        else:
            raise BagError(f"write_image: expected [H, W, 3] or [H, W] uint8, got shape {rgb.shape}",
                           "pass an RGB or grayscale image")
        h, w = rgb.shape[:2]
        Image = typestore().types[IMAGE]
        msg = Image(header=_header(stamp_ns, frame_id), height=h, width=w, encoding=encoding,
                    is_bigendian=0, step=rgb.strides[0], data=rgb.reshape(-1))
        self.write(topic, IMAGE, msg, stamp_ns)

    def write_compressed(self, topic: str, stamp_ns: int, data: bytes, frame_id: str, fmt: str = "jpeg") -> None:
        """data: encoded jpeg (or png with fmt="png") bytes."""
        Compressed = typestore().types[COMPRESSED]
        msg = Compressed(header=_header(stamp_ns, frame_id), format=fmt,
                         data=np.frombuffer(bytes(data), dtype=np.uint8))
        self.write(topic, COMPRESSED, msg, stamp_ns)

    def write_camera_info(self, topic: str, stamp_ns: int, intrinsics: Intrinsics, frame_id: str = "camera",
                          distortion: Iterable[float] = ()) -> None:
        """A plumb_bob camera: D = `distortion` (k1, k2, p1, p2, k3; missing ones 0, so () is a pinhole)."""
        d = np.zeros(5)
        given = np.asarray(list(distortion), dtype=np.float64)
        if len(given) > 5:
            raise BagError(f"write_camera_info: {len(given)} distortion coefficients", "plumb_bob takes at most 5")
        d[:len(given)] = given
        ts = typestore()
        K = intrinsics.matrix()
        P = np.zeros((3, 4))
        P[:, :3] = K
        msg = ts.types[CAMERA_INFO](
            header=_header(stamp_ns, frame_id), height=intrinsics.height, width=intrinsics.width,
            distortion_model="plumb_bob", d=d, k=K.reshape(-1), r=np.eye(3).reshape(-1),
            p=P.reshape(-1), binning_x=0, binning_y=0,
            roi=ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                             do_rectify=False))
        self.write(topic, CAMERA_INFO, msg, stamp_ns)

    def write_pose(self, topic: str, stamp_ns: int, T_ct_cam_mm: np.ndarray, frame_id: str = "ct") -> None:
        """T_ct_cam_mm: [4, 4] in mm -> PoseStamped in metres."""
        ts = typestore()
        t, q = pose_msg_fields_mm_to_m(T_ct_cam_mm)
        pose = ts.types["geometry_msgs/msg/Pose"](
            position=ts.types["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            orientation=ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                                 z=float(q[2]), w=float(q[3])))
        self.write(topic, POSE, ts.types[POSE](header=_header(stamp_ns, frame_id), pose=pose), stamp_ns)


# --- reading -------------------------------------------------------------------------
def _open_reader(path: Path):
    from rosbags.rosbag2 import Reader
    if not path.exists():
        raise BagError(f"bag {path} does not exist", "pass a rosbag2 folder or its .mcap file")
    try:
        reader = Reader(path)
        reader.open()
    except Exception as e:  # noqa: BLE001 - any failure to open means the same thing to the user
        raise BagError(f"{path} is not a readable rosbag2 bag ({type(e).__name__}: {e})",
                       "pass a rosbag2 folder (with metadata.yaml) or an .mcap file") from None
    return reader


def _offered_qos(latched: bool):
    """A rosbag2 offered-QoS entry: reliable, keep last 1 when latched (as a latched topic is), else 100."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    never = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1 if latched else 100, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               deadline=never, lifespan=never, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=never, avoid_ros_namespace_conventions=False)


def latched_topics(path: str | os.PathLike) -> set[str]:
    """The bag's topics whose recorded publishers all offered transient_local (latched) durability."""
    from rosbags.interfaces import QosDurability
    reader = _open_reader(Path(path))
    try:
        return {c.topic for c in reader.connections
                if (qs := getattr(c.ext, "offered_qos_profiles", None))
                and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in qs)}
    finally:
        reader.close()


def bag_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """topic -> (msgtype, message count)."""
    reader = _open_reader(Path(path))
    try:
        return {t: (info.msgtype, info.msgcount) for t, info in reader.topics.items()}
    finally:
        reader.close()


def read_raw(path: str | os.PathLike, topics: Iterable[str] | None = None
             ) -> Iterator[tuple[str, str, int, bytes]]:
    """Yield (topic, msgtype, log_time_ns, cdr bytes) in log-time order, without deserialising."""
    reader = _open_reader(Path(path))
    try:
        wanted = None if topics is None else set(topics)
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        if wanted is not None and (missing := wanted - {c.topic for c in conns}):
            raise BagError(f"{path} has no topic {', '.join(sorted(missing))} "
                           f"(it has {', '.join(sorted(reader.topics)) or 'none'})", "choose topics the bag has")
        messages = reader.messages(connections=conns)
        while True:
            try:
                conn, log_ns, data = next(messages)
            except StopIteration:
                return
            except Exception as e:  # noqa: BLE001 - a damaged chunk, CRC or record: name the bag
                raise BagError(f"{path} is damaged: reading stopped at a bad record ({type(e).__name__}: {e})",
                               "re-record or re-copy the bag; the messages before the damage were read") from None
            yield conn.topic, conn.msgtype, int(log_ns), data
    finally:
        reader.close()


def read_messages(path: str | os.PathLike, topics: Iterable[str] | None = None
                  ) -> Iterator[tuple[str, str, int, Any]]:
    """Yield (topic, msgtype, log_time_ns, msg) in log-time order; msg is a rosbags dataclass."""
    ts = typestore()
    for topic, msgtype, log_ns, data in read_raw(path, topics):
        if msgtype not in ts.types:
            raise BagError(f"{path}: topic {topic} is {msgtype}, not a ROS 2 Jazzy standard message",
                           "read its raw CDR bytes with bags.io.read_raw, or choose other topics")
        yield topic, msgtype, log_ns, ts.deserialize_cdr(data, msgtype)


def read_poses(path: str | os.PathLike, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """PoseStamped messages of `topic` -> (stamps_ns [N] int64 header stamps, T [N, 4, 4] mm)."""
    stamps, poses = [], []
    for _, msgtype, _, msg in read_messages(path, [topic]):
        if msgtype != POSE:
            raise BagError(f"{topic} in {path} is {msgtype}, not {POSE}", "pass a PoseStamped topic")
        stamps.append(stamp_ns_of(msg))
        poses.append(pose_from_msg_m_to_mm(msg.pose))
    return np.asarray(stamps, dtype=np.int64), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)


def mcap_files(path: str | os.PathLike) -> list[Path]:
    """The .mcap storage file(s) of a bag folder (or the file itself)."""
    path = Path(path)
    return [path] if path.is_file() else sorted(path.glob("*.mcap"))
