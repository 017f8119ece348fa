"""`gabl bench ros`: a publisher process -> the localizer node (own process) -> this process as the
subscriber, over real DDS. Per setting: sustained pose rate, latency image stamp -> pose receipt
(p50, p99), frames dropped, node CPU %. The publisher stamps each frame with the wall clock at publish.
The subscriber also takes /bronchoscope/path, as RViz showing the trajectory does. `--sweep NAME=V1,V2`
runs every setting once per value of one node parameter (e.g. `threads=1,2`), all in one run.
"""
from __future__ import annotations

import argparse
import os
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Fast DDS reads its XML profile from this variable when a process starts its first ROS context.
DDS_PROFILE_VAR = "FASTRTPS_DEFAULT_PROFILES_FILE"
# name, image size (h, w) or None for the model's input size, reliability of publisher and node
SETTINGS = [("model input, best effort", None, "best_effort"),
            ("1280x720, best effort", (720, 1280), "best_effort"),
            ("1280x720, reliable", (720, 1280), "reliable")]


def stamped(cdr: bytes, stamp_ns: int) -> bytes:
    """A serialized message with a Header first (CDR, little endian) -> the same with header.stamp set
    (int32 sec and uint32 nanosec right after the 4-byte encapsulation header)."""
    if cdr[:2] != b"\x00\x01":
        raise ValueError("expected little-endian CDR")
    out = bytearray(cdr)
    struct.pack_into("<iI", out, 4, *divmod(stamp_ns, 1_000_000_000))
    return bytes(out)


def publish(h: int, w: int, fps: float, seconds: float, reliability: str) -> None:
    """The publisher role: rgb8 frames of h x w at fps for `seconds`, after a subscriber matched."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    from .conversions import qos
    from .entry import StopFlag, init_rclpy
    stop = StopFlag()
    rclpy = init_rclpy()
    node = rclpy.create_node("gabl_bench_camera")
    try:
        pub = node.create_publisher(Image, "/bronchoscope/image_raw", qos(reliability, 5))
        frames = np.random.default_rng(0).integers(0, 256, (8, h, w, 3), dtype=np.uint8)
        # Serialized once: rclpy converts a Python Image field by field (tens of ms at 1280x720 here),
        # which would measure this publisher, not the node; a camera driver in C++ costs next to nothing.
        msgs = [serialize_message(Image(height=h, width=w, encoding="rgb8", step=w * 3, data=f.tobytes()))
                for f in frames]
        t_end = time.monotonic() + 20
        while pub.get_subscription_count() == 0 and time.monotonic() < t_end and not stop:
            time.sleep(0.05)
        time.sleep(1.0)
        print("publishing", flush=True)
        n, sent = int(fps * seconds), 0
        t0 = time.monotonic()
        for i in range(n):
            if stop:
                break
            pub.publish(stamped(msgs[i % len(msgs)], time.time_ns()))
            sent += 1
            delay = t0 + (i + 1) / fps - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        print(f"published {sent}", flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_setting(name, size, reliability, model: Path, prior: Path, fps: float, seconds: float, env,
                node_param: tuple[str, str] | None = None) -> dict:
    import rclpy
    from geometry_msgs.msg import PoseStamped

    from gabl_core.runtime.onnx_model import load_model

    from .conversions import qos, stamp_to_ns
    from .procs import Child
    h, w = size or load_model(model, 1)[2].input_size
    from nav_msgs.msg import Path as PathMsg
    params = [f"prior:={prior}", f"model:={model}", f"qos_reliability:={reliability}"]
    params += [f"{node_param[0]}:={node_param[1]}"] if node_param else []
    node = Child("localizer", ["-m", "gabl_ros.localizer", "--ros-args"] + [a for x in params for a in ("-p", x)], env)
    pub = None
    received: list[tuple[int, int]] = []
    paths: list[int] = []   # poses in each path message
    sub_node = None
    try:
        node.wait_for("localizing on", 120)
        sub_node = rclpy.create_node("gabl_bench_subscriber")
        sub_node.create_subscription(PoseStamped, "/bronchoscope/pose",
                                     lambda m: received.append((stamp_to_ns(m.header.stamp), time.time_ns())),
                                     qos("reliable", 100))
        sub_node.create_subscription(PathMsg, "/bronchoscope/path", lambda m: paths.append(len(m.poses)),
                                     qos("reliable", 10))
        # The camera starts once this subscriber sees the node's outputs: the node publishes the path only to
        # a subscriber it has matched, and on a loaded machine discovery can take longer than a short run.
        t_end = time.monotonic() + 30
        while (min(sub_node.count_publishers(t) for t in ("/bronchoscope/pose", "/bronchoscope/path")) == 0
               and time.monotonic() < t_end):
            rclpy.spin_once(sub_node, timeout_sec=0.05)
        pub = Child("camera", ["-m", "gabl_ros.bench", "--publisher", f"{h},{w},{fps},{seconds},{reliability}"], env)
        t_end = time.monotonic() + 60
        while "publishing" not in pub.output and time.monotonic() < t_end and pub.proc.poll() is None:
            rclpy.spin_once(sub_node, timeout_sec=0.05)
        c0, t0 = _cpu_s(node.proc.pid), time.monotonic()
        while pub.proc.poll() is None:
            rclpy.spin_once(sub_node, timeout_sec=0.05)
        t_pub = time.monotonic()
        t_end = t_pub + 1.0
        while time.monotonic() < t_end:
            rclpy.spin_once(sub_node, timeout_sec=0.05)
        cpu = 100.0 * (_cpu_s(node.proc.pid) - c0) / (t_pub - t0)
    finally:
        if pub is not None:
            pub.stop()
        node.stop()
        if sub_node is not None:
            sub_node.destroy_node()
    sent = int(fps * seconds)
    lat = np.array([(r - s) / 1e6 for s, r in received]) if received else np.array([np.nan])
    stamps = np.array([s for s, _ in received])
    rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9) if len(stamps) > 1 else 0.0
    swept = {node_param[0]: node_param[1]} if node_param else {}
    return {"setting": name, "image": f"{w}x{h}", "qos": reliability, **swept, "sent": sent,
            "poses": len(received), "dropped": sent - len(received), "rate_hz": rate, "latency_p50_ms": float(np.percentile(lat, 50)),
            "latency_p99_ms": float(np.percentile(lat, 99)), "node_cpu_%": cpu, "paths": len(paths)}


def main(argv: list[str], prog: str = "gabl bench ros") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=None, help="model folder (default: the shipped one)")
    p.add_argument("--prior", type=Path, default=None, help="prior bundle made for the model (default: bags/demo/prior.npz)")
    p.add_argument("--fps", type=float, default=30.0, help="camera rate")
    p.add_argument("--seconds", type=float, default=10.0, help="duration per setting")
    p.add_argument("--only", type=int, nargs="+", help="run only these settings (0-based)")
    p.add_argument("--sweep", metavar="NAME=V1,V2", help="one node parameter (config/localizer.yaml) and its "
                                                         "values, each a run of every setting (e.g. threads=1,2)")
    p.add_argument("--dds-profile", type=Path, default=None,
                   help="a Fast DDS XML profile for all three processes (FASTRTPS_DEFAULT_PROFILES_FILE), e.g. "
                        "config/fastdds_large_images.xml for HD frames (default: the environment's, if any)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--publisher", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.publisher:
        h, w, fps, seconds, rel = a.publisher.split(",")
        publish(int(h), int(w), float(fps), float(seconds), rel)
        return 0
    from gabl_core.errors import GablError
    from gabl_core.report import emit, table
    from gabl_core.runtime.onnx_model import FRAME_STEP, default_model_dir

    if a.fps <= 0 or a.seconds <= 0:
        raise GablError(f"--fps {a.fps:g} and --seconds {a.seconds:g} must be > 0", "pass e.g. --fps 30 --seconds 10")
    if a.only is not None and (bad := [i for i in a.only if not 0 <= i < len(SETTINGS)]):
        raise GablError(f"--only {' '.join(map(str, bad))}: no such setting",
                        f"choose from 0..{len(SETTINGS) - 1} ({'; '.join(f'{i}: {s[0]}' for i, s in enumerate(SETTINGS))})")

    swept: list[tuple[str, str] | None] = [None]
    if a.sweep is not None:
        from .localizer import PARAMS
        name, _, values = a.sweep.partition("=")
        own = ("prior", "model", "qos_reliability")   # set by each setting
        if name not in PARAMS or name in own or not values or "" in values.split(","):
            raise GablError(f"--sweep {a.sweep}: not NAME=V1,V2,... with NAME a node parameter other than "
                            f"{', '.join(own)}", "pass e.g. --sweep threads=1,2 (names: config/localizer.yaml)")
        # as the YAML types it (rcl refuses 1000 for a float parameter): 1000 -> 1000.0
        kind = type(PARAMS[name][0])
        try:
            swept = [(name, repr(float(v)) if kind is float else str(int(v)) if kind is int else v)
                     for v in values.split(",")]
        except ValueError:
            raise GablError(f"--sweep {a.sweep}: {name} takes {kind.__name__} values",
                            f"pass e.g. --sweep {name}={PARAMS[name][0]}") from None

    from .entry import init_rclpy
    from .procs import isolated_ros_env
    # absolute: the node runs in the repository root (procs.Child), where a relative path means another file
    model = (a.model or default_model_dir()).absolute()
    prior = (a.prior or Path(__file__).resolve().parents[1] / "bags" / "demo" / "prior.npz").absolute()
    if not (model / FRAME_STEP).is_file():
        raise GablError(f"no model at {model}", "pass --model MODEL_DIR (an export of `gabl export`)")
    if not prior.is_file():
        raise GablError(f"no prior bundle at {prior}", "pass --prior PRIOR.npz made for the model")
    if a.dds_profile is not None and not a.dds_profile.is_file():
        raise GablError(f"--dds-profile {a.dds_profile} does not exist", "pass a Fast DDS XML profile, e.g. "
                        "config/fastdds_large_images.xml")
    env = isolated_ros_env()
    if a.dds_profile is not None:
        env[DDS_PROFILE_VAR] = str(a.dds_profile.absolute())
    dds_profile = env.get(DDS_PROFILE_VAR) or None
    # this process is the subscriber: read by Fast DDS when rclpy starts, below
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", DDS_PROFILE_VAR) if k in env})
    rclpy = init_rclpy()
    try:
        rows = [run_setting(*SETTINGS[i], model, prior, a.fps, a.seconds, env, sw)
                for sw in swept for i in (a.only if a.only is not None else range(len(SETTINGS)))]
    finally:
        rclpy.try_shutdown()
    emit({"fps": a.fps, "seconds": a.seconds, "model": str(model), "dds_profile": dds_profile, "rows": rows},
         table(rows, title=f"{prog}: publisher -> localizer node -> subscriber over DDS, {a.fps:g} fps, {a.seconds:g} s"
                           f", DDS profile: {dds_profile or 'none (Fast DDS built-in transports)'}"),
         a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
