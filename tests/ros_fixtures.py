"""Helpers for the tests that run real rclpy/DDS: an isolated ROS environment (random domain,
localhost discovery), the model + prior the node is started with, and the node as a subprocess."""
from __future__ import annotations

import os
import random
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import runtime_fixtures as fx  # noqa: E402

from gabl_core.errors import GablError  # noqa: E402
from gabl_ros.procs import Child, isolated_ros_env  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
UNTRAINED = REPO / "data" / "untrained_realtime"
FASTDDS_PROFILE = Path(__file__).with_name("fastdds_udp_loopback.xml")


def ros_env() -> dict[str, str]:
    """os.environ for this test session (set in this process too, for the in-process clients): one
    random ROS domain (gabl_ros.procs.isolated_ros_env), and Fast DDS on UDP over loopback alone
    (FASTDDS_PROFILE: no shared memory, discovery and data on 127.0.0.1 only).

    Why not the shared-memory transport: it keeps port mutexes and segments in /dev/shm across
    processes, the tests SIGKILL a child that does not stop, and Fast DDS is known to deadlock there
    (eProsima/Fast-DDS#1144, ros2/rmw_fastrtps#908). CI once hung past its limit in test_node.py's
    teardown or test_node_bag.py's first test, with no output to say where. UDP on
    loopback is the same DDS, with nothing shared between processes but sockets. The discovery range
    is SUBNET because rmw_fastrtps's LOCALHOST range turns shared memory back on; the profile's
    interface whitelist keeps it on loopback."""
    os.environ.setdefault("GABL_TEST_DOMAIN", str(random.SystemRandom().randint(20, 200)))
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") == "rmw_fastrtps_cpp":
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        for var in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):   # Fast DDS 2, 3
            os.environ[var] = str(FASTDDS_PROFILE)
    else:   # another DDS: the profile means nothing to it, so keep discovery on this host
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_LOCALHOST_ONLY", None)   # deprecated in Jazzy; the range above replaces it
    os.environ.update(isolated_ros_env(int(os.environ["GABL_TEST_DOMAIN"])))
    return dict(os.environ)


def model_and_prior(tmp: Path) -> tuple[Path, Path]:
    """A real ONNX pair and a prior bundle made for it: the untrained export where it exists
    (data/untrained_realtime), else the contract-shaped tiny export of tests/runtime_fixtures.py."""
    from gabl_core.errors import ModelError
    from gabl_core.runtime.onnx_model import load_model
    try:
        model = UNTRAINED
        info = load_model(model, 1)[2]
    except ModelError:   # not exported yet (or of another contract version)
        model = fx.export_tiny_model(tmp / "model")
        info = load_model(model, 1)[2]
    bundle = fx.make_bundle(depth=info.depth_size[0])
    bundle.intrinsics = info.depth_intrinsics
    return model, bundle.save(tmp / "prior.npz")


class NodeProcess(Child):
    """The localizer in its own process (gabl_ros.procs.Child), with test-side helpers."""

    def __init__(self, *ros_params: str, cmd: list[str] | None = None, env=None):
        args = [a for p in ros_params for a in ("-p", p)]
        cmd = (cmd or [sys.executable, "-m", "gabl_ros.localizer"]) + (["--ros-args", *args] if args else [])
        super().__init__("localizer", cmd[1:], env or ros_env(), executable=cmd[0])

    def wait_for(self, text: str, timeout: float = 30.0) -> bool:
        """-> whether `text` appeared before the timeout or the process ended (tests assert on it)."""
        try:
            super().wait_for(text, timeout)
            return True
        except GablError:
            return False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")


def frames(n: int, size=(48, 64), seed: int = 0) -> np.ndarray:
    """[n, H, W, 3] uint8 deterministic test frames."""
    return np.random.default_rng(seed).integers(0, 256, (n, *size, 3), dtype=np.uint8)
