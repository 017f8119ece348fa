"""`gabl bench ros`: the benchmark runs end to end over real DDS (publisher, node and subscriber in their own
processes) and reports each onnxruntime thread count it sweeps."""
import json
import subprocess
import sys

import pytest

import ros_fixtures as rf
from gabl_core.cli import main

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed: run `make setup`")


def test_bench_ros_sweeps_thread_counts_in_one_run():
    cmd = [sys.executable, "-m", "gabl_core.cli", "bench", "ros", "--only", "0", "--seconds", "1",
           "--threads", "1,2", "--json"]
    r = subprocess.run(cmd, cwd=rf.REPO, env=rf.ros_env(), capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rows = json.loads(r.stdout.strip().splitlines()[-1])["rows"]
    assert [row["threads"] for row in rows] == [1, 2]
    # the shipped model at its input size, 30 fps for 1 s: poses come back, never more than were sent
    assert all(row["image"] == "128x128" and row["sent"] == 30 and 0 < row["poses"] <= 30 for row in rows)
    assert all(row["latency_p50_ms"] > 0 and row["latency_p99_ms"] >= row["latency_p50_ms"] for row in rows)


@pytest.mark.parametrize("bad", ["0", "a,1", "1,65"])
def test_bench_ros_bad_thread_counts_are_a_clear_error(bad, capsys):
    assert main(["bench", "ros", "--threads", bad]) == 2
    assert f"--threads {bad}: not a list of thread counts in [1, 64]" in capsys.readouterr().err
