"""Helpers for the tests that run real rclpy/DDS: an isolated ROS environment (random domain,
localhost discovery), the model + prior the node is started with, and the node as a subprocess."""
from __future__ import annotations

import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import runtime_fixtures as fx  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
UNTRAINED = REPO / "data" / "untrained_realtime"


def ros_env() -> dict[str, str]:
    """os.environ for this test session: one random ROS domain, discovery on localhost only."""
    if "GABL_TEST_DOMAIN" not in os.environ:
        os.environ["GABL_TEST_DOMAIN"] = str(random.SystemRandom().randint(20, 200))
    os.environ["ROS_DOMAIN_ID"] = os.environ["GABL_TEST_DOMAIN"]
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_LOCALHOST_ONLY", None)   # deprecated in Jazzy; the range above replaces it
    os.environ["PYTHONUNBUFFERED"] = "1"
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


class NodeProcess:
    """The localizer in its own process; its output is collected on a thread."""

    def __init__(self, *ros_params: str, cmd: list[str] | None = None, env=None):
        args = [a for p in ros_params for a in ("-p", p)]
        self.cmd = (cmd or [sys.executable, "-m", "gabl_ros.localizer"]) + (["--ros-args", *args] if args else [])
        self.proc = subprocess.Popen(self.cmd, cwd=REPO, env=env or ros_env(), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout: float = 30.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if text in self.output:
                return True
            if self.proc.poll() is not None:
                time.sleep(0.2)
                return text in self.output
            time.sleep(0.05)
        return False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, as Ctrl-C does; -> exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(2)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(2.0)
        return self.proc.returncode


def frames(n: int, size=(48, 64), seed: int = 0) -> np.ndarray:
    """[n, H, W, 3] uint8 deterministic test frames."""
    return np.random.default_rng(seed).integers(0, 256, (n, *size, 3), dtype=np.uint8)
