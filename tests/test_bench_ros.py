"""`gabl bench ros`: the benchmark runs end to end over real DDS (publisher, node and subscriber in their own
processes) and reports each value of the node parameter it sweeps."""
import json
import subprocess
import sys

import pytest

import ros_fixtures as rf
from gabl_core.cli import main

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed: run `make setup`")


def test_bench_ros_sweeps_a_node_parameter_in_one_run():
    cmd = [sys.executable, "-m", "gabl_core.cli", "bench", "ros", "--only", "0", "--seconds", "1",
           "--sweep", "threads=1,2", "--json"]
    r = subprocess.run(cmd, cwd=rf.REPO, env=rf.ros_env(), capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rows = json.loads(r.stdout.strip().splitlines()[-1])["rows"]
    assert [row["threads"] for row in rows] == ["1", "2"]
    # the shipped model at its input size, 30 fps for 1 s: poses come back, never more than were sent
    assert all(row["image"] == "128x128" and row["sent"] == 30 and 0 < row["poses"] <= 30 for row in rows)
    assert all(row["latency_p50_ms"] > 0 and row["latency_p99_ms"] >= row["latency_p50_ms"] for row in rows)
    assert all(1 <= row["paths"] <= 3 for row in rows)    # the path at 2 Hz by image stamps, over 1 s


@pytest.mark.parametrize("bad", ["threads", "threads=", "threads=1,", "no_such=1", "prior=x.npz"])
def test_bench_ros_bad_sweeps_are_a_clear_error(bad, capsys):
    assert main(["bench", "ros", "--sweep", bad]) == 2
    assert f"--sweep {bad}: not NAME=V1,V2,..." in capsys.readouterr().err
    assert main(["bench", "ros", "--sweep", "threads=two"]) == 2
    assert "--sweep threads=two: threads takes int values" in capsys.readouterr().err


def test_bench_ros_a_swept_value_out_of_range_names_the_range():
    cmd = [sys.executable, "-m", "gabl_core.cli", "bench", "ros", "--only", "0", "--seconds", "1",
           "--sweep", "path_rate_hz=0"]      # an int for a float parameter: typed as the YAML types it
    r = subprocess.run(cmd, cwd=rf.REPO, env=rf.ros_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "parameter 'path_rate_hz' is out of its range [0.01, 1000.0]" in r.stderr, r.stderr[-2000:]


def test_the_publisher_stamps_a_serialized_image_in_place():
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Image

    from gabl_ros.bench import stamped
    cdr = serialize_message(Image(height=2, width=3, encoding="rgb8", step=9, data=bytes(range(18))))
    msg = deserialize_message(stamped(cdr, 1_765_000_123_456_789_012), Image)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_000_123, 456_789_012)
    assert (msg.height, msg.width, msg.encoding, bytes(msg.data)) == (2, 3, "rgb8", bytes(range(18)))


def test_hd_frames_arrive_best_effort_with_the_shipped_dds_profile():
    """config/fastdds_large_images.xml (shared memory with large segments): 2.7 MB frames under best-effort
    QoS arrive whole; with Fast DDS's built-in transports most lose a UDP fragment (README, the node's benchmark)."""
    profile = rf.REPO / "config" / "fastdds_large_images.xml"
    cmd = [sys.executable, "-m", "gabl_core.cli", "bench", "ros", "--only", "1", "--seconds", "1", "--fps", "5",
           "--dds-profile", str(profile), "--json"]
    r = subprocess.run(cmd, cwd=rf.REPO, env=rf.ros_env(), capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["dds_profile"] == str(profile)
    (row,) = out["rows"]
    assert row["image"] == "1280x720" and row["qos"] == "best_effort" and row["sent"] == 5
    assert row["poses"] >= 4, row


def test_bench_ros_names_a_missing_dds_profile(capsys):
    assert main(["bench", "ros", "--dds-profile", "no/such.xml"]) == 2
    assert "--dds-profile no/such.xml does not exist" in capsys.readouterr().err
