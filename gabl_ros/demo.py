"""`gabl demo`: the localizer on the bundled demo, end to end over real ROS 2.

Starts the localizer node (its own process) on bags/demo/prior.npz with the shipped model, records
its poses and the ground truth to a temporary MCAP, replays the bundled demo bag with its original
timing, prints a live rate line, then the accuracy table (training/evaluate.py's bag mode) and fps.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from gabl_core.errors import GablError

DEMO = Path(__file__).resolve().parents[1] / "bags" / "demo"
RECORD_TOPICS = ["/bronchoscope/pose", "/bronchoscope/pose_gt", "/bronchoscope/pose_with_covariance",
                 "/bronchoscope/branch"]


def find_demo_bag(folder: Path) -> Path:
    """The first rosbag2 folder (metadata.yaml) or .mcap file in `folder`."""
    bags = sorted(p.parent for p in folder.glob("*/metadata.yaml")) + sorted(folder.glob("*.mcap"))
    if not bags:
        raise GablError(f"no demo bag in {folder}",
                        "create it with the simulator (`gabl simulate --demo` writes bags/demo/), or pass --bag BAG")
    return bags[0]


class Monitor:
    """Subscribes to /diagnostics and /bronchoscope/pose for the live line (in this process)."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped

        from .conversions import qos
        from .entry import SpinThread, init_rclpy
        init_rclpy()
        self.rclpy = rclpy
        self.node = rclpy.create_node("gabl_demo_monitor")
        self.diag: dict[str, str] = {}
        self.poses = 0
        self.branch = ""
        self.streaming_rate_hz = 0.0   # the node's rate while frames came (it reports 0 once they stop)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, qos("reliable", 10))
        self.node.create_subscription(PoseStamped, "/bronchoscope/pose", self._on_pose, qos("reliable", 100))
        from std_msgs.msg import String
        self.node.create_subscription(String, "/bronchoscope/branch", self._on_branch, qos("reliable", 10))
        self.spin = SpinThread(self.node)

    def _on_diag(self, msg):
        for st in msg.status:
            if st.name == "gabl_ros: localizer":
                self.diag = {kv.key: kv.value for kv in st.values}
                rate = float(self.diag.get("rate_hz", 0) or 0)
                if rate > 0:
                    self.streaming_rate_hz = rate

    def _on_pose(self, msg):
        self.poses += 1

    def _on_branch(self, msg):
        self.branch = msg.data

    def line(self) -> str:
        d = self.diag
        return (f"frames {d.get('frames', 0):>5}  poses {self.poses:5d}  rate {float(d.get('rate_hz', 0)):5.1f} Hz  "
                f"latency p50 {float(d.get('latency_ms_p50', 0)):5.1f} ms p99 {float(d.get('latency_ms_p99', 0)):5.1f} ms  "
                f"drops {d.get('drops', 0)}  bad {d.get('bad_frames', 0)}  mode {d.get('mode', '-'):6s}  {self.branch}")

    def close(self):
        self.spin.close()
        self.rclpy.try_shutdown()


def run_demo(bag: Path, prior: Path, model: Path | None, rate: float = 1.0, keep: Path | None = None,
             image_qos: str = "best_effort", verbose: bool = False) -> dict:
    from gabl_core.report import table
    from gabl_core.runtime.onnx_model import FRAME_STEP, default_model_dir
    from training.evaluate import evaluate_bag

    from .entry import StopFlag
    from .procs import Child, isolated_ros_env

    # The child processes run in the repository root (procs.Child): a relative path would be read there.
    bag, prior = Path(bag).absolute(), Path(prior).absolute()
    keep = None if keep is None else Path(keep).absolute()
    if not bag.exists():
        raise GablError(f"bag {bag} does not exist", "pass --bag with a rosbag2 folder or an .mcap file")
    if not prior.is_file():
        raise GablError(f"the demo prior {prior} is not there",
                        "create it with the simulator (`gabl simulate --demo`), or pass --prior FILE")
    model_dir = Path(model).absolute() if model else default_model_dir()
    if not (model_dir / FRAME_STEP).is_file():
        raise GablError(f"the model {model_dir} is not there yet (the trained real-time model is shipped in "
                        f"gabl_core/models/realtime/)", "pass --model MODEL_DIR with an export (`gabl export`)")
    stop = StopFlag()
    env = isolated_ros_env()
    print(f"gabl demo: bag {bag}, prior {prior}, model {model_dir} (ROS_DOMAIN_ID {env['ROS_DOMAIN_ID']})", flush=True)
    tmp = tempfile.TemporaryDirectory(prefix="gabl-demo-")
    out = Path(keep) if keep else Path(tmp.name) / "demo_output"
    children: list[Child] = []
    monitor = None
    try:
        loc = Child("localizer", ["-m", "gabl_ros.localizer", "--ros-args", "-p", f"prior:={prior}",
                                  "-p", f"model:={model_dir}", "-p", f"qos_reliability:={image_qos}",
                                  "-p", "diagnostics_period_s:=0.5"], env, echo=verbose)
        children.append(loc)
        loc.wait_for("localizing on", 120)
        rec = Child("record", ["-m", "bags.record", *RECORD_TOPICS, "--out", str(out), "--overwrite"], env, echo=verbose)
        children.append(rec)
        rec.wait_for("record: recording", 60)
        import os
        os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
        monitor = Monitor()
        time.sleep(1.0)   # discovery between the three processes
        rep = Child("replay", ["-m", "bags.replay", str(bag), "--rate", str(rate), "--image-qos", image_qos,
                               "--wait-subscribers", "10"], env, echo=verbose)
        children.append(rep)
        t0 = time.monotonic()
        tty, ticks = sys.stdout.isatty(), 0
        while rep.proc.poll() is None and not stop:
            if tty:   # one live line, rewritten in place
                print("\r" + monitor.line() + "\x1b[K", end="", flush=True)
            elif ticks % 6 == 0:   # a log (CI, a pipe): a line every 3 s
                print(monitor.line(), flush=True)
            ticks += 1
            stop.wait(0.5)
        if stop:
            raise KeyboardInterrupt
        if rep.proc.returncode != 0:
            raise GablError(f"replay failed:\n{rep.output.strip()}", "see the message above")
        time.sleep(1.0)   # the last poses
        print(("\r" if tty else "") + monitor.line() + ("\x1b[K" if tty else ""), flush=True)
        wall = time.monotonic() - t0
        diag = dict(monitor.diag)
        rec.stop()
        if rec.proc.returncode != 0:
            raise GablError(f"record failed:\n{rec.output.strip()}", "see the message above")
        loc_rc = loc.stop()
        row = evaluate_bag(out, "/bronchoscope/pose", "/bronchoscope/pose_gt", Path(prior))
        row.update({"node_rate_hz": monitor.streaming_rate_hz,
                    "latency_p50_ms": float(diag.get("latency_ms_p50", 0) or 0),
                    "latency_p99_ms": float(diag.get("latency_ms_p99", 0) or 0),
                    "drops": int(diag.get("drops", 0) or 0)})
        print()
        print(table([row], title=f"gabl demo: accuracy of the localizer node on {bag.name} ({wall:.1f} s)"))
        if keep:
            print(f"recorded output kept in {out}")
        if loc_rc != 0:
            raise GablError(f"the localizer exited with {loc_rc}:\n{loc.output[-2000:]}", "see the message above")
        return row
    finally:
        if monitor is not None:
            monitor.close()
        for c in reversed(children):
            c.stop()
        tmp.cleanup()
        stop.restore()


def main(argv: list[str], prog: str = "gabl demo") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--bag", type=Path, default=None, help="bag to replay (default: the one in bags/demo/)")
    p.add_argument("--prior", type=Path, default=DEMO / "prior.npz", help="prior bundle (default: bags/demo/prior.npz)")
    p.add_argument("--model", type=Path, default=None, help="model folder (default: the shipped real-time model)")
    p.add_argument("--rate", type=float, default=1.0, help="replay speed factor")
    p.add_argument("--image-qos", choices=("best_effort", "reliable"), default="best_effort",
                   help="image QoS of replay and node")
    p.add_argument("--keep", type=Path, default=None, help="keep the recorded output bag here")
    p.add_argument("--verbose", "-v", action="store_true", help="show the output of the node, replay and record")
    a = p.parse_args(argv)
    run_demo(a.bag or find_demo_bag(DEMO), a.prior, a.model, a.rate, a.keep, a.image_qos, a.verbose)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
