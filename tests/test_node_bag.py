"""End to end over real DDS: a bag replayed at 5x its 30 fps -> the node (own process, with a frame
queue and reliable images) -> recorded to MCAP. Every frame gets a pose with its stamp, in metres and frame `ct`, and the accuracy equals the offline
run of the same frames; record closes a readable bag on SIGINT; replay's remap and rate work."""
from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest

import ros_fixtures as rf
from bags.io import BagWriter, bag_topics, latched_topics, read_messages, read_poses
from gabl_core.geometry import look_at
from gabl_core.prior.bundle import PriorBundle
from gabl_core.runtime import Localizer, prepare_image
from gabl_core.runtime.metrics import summarize

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed: run `make setup`")

N = 45
STAMP0 = 1_900_000_000_000_000_000
DT = 33_333_333


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bag")
    model, prior = rf.model_and_prior(tmp)
    rgbs = rf.frames(N, size=(60, 80), seed=7)
    z = np.linspace(5, 55, N)
    eye = np.stack([np.zeros(N), np.zeros(N), z], 1)
    T_gt = look_at(eye, eye + [0, 0, 5.0])
    stamps = STAMP0 + np.arange(N) * DT
    with BagWriter(tmp / "in") as bag:
        for s, f, T in zip(stamps, rgbs, T_gt):
            bag.write_image("/cam/image", int(s), f, "camera")
            bag.write_pose("/bronchoscope/pose_gt", int(s), T, "ct")
    return tmp, model, prior, rgbs, T_gt, stamps


def py(*args, env):
    return subprocess.Popen([sys.executable, *args], cwd=rf.REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def test_replayed_bag_every_frame_gets_its_pose(case):
    tmp, model, prior, rgbs, T_gt, stamps = case
    env = rf.ros_env()
    # A queue, so that no frame is lost while the node falls behind: the default (1) keeps only the
    # newest frame, and a loaded CI machine then drops a few of 45 (seen: 4).
    node = rf.NodeProcess(f"prior:={prior}", f"model:={model}", "frame_id:=ct_test", "frame_queue:=100",
                          "qos_reliability:=reliable", "qos_depth:=100")
    rec = None
    try:
        assert node.wait_for("localizing on", 60), node.output
        rec = rf.NodeProcess(cmd=[sys.executable, "-m", "bags.record", "/bronchoscope/pose", "/bronchoscope/pose_gt",
                                  "/diagnostics", "--out", str(tmp / "out")], env=env)
        # The recorder must have found the node's pose publisher before the first frame, or the first
        # poses are published before anyone records them (seen once in a full run: 40 of 45).
        assert rec.wait_for("record: /bronchoscope/pose: ", 30), rec.output
        time.sleep(0.3)
        rep = subprocess.run([sys.executable, "-m", "bags.replay", str(tmp / "in"), "--remap",
                              "/cam/image:=/bronchoscope/image_raw", "--wait-subscribers", "15",
                              "--rate", "5", "--image-qos", "reliable", "--image-depth", "100"],
                             cwd=rf.REPO, env=env, capture_output=True, text=True, timeout=60)
        assert rep.returncode == 0 and f"published {2 * N} messages" in rep.stdout, rep.stdout + rep.stderr
        time.sleep(1.0)
    finally:
        rec_rc = rec.stop() if rec is not None else None
        node_rc = node.stop()
    assert rec_rc == 0, rec.output
    assert node_rc == 0, node.output
    s_est, T_est = read_poses(tmp / "out", "/bronchoscope/pose")
    s_gt, _ = read_poses(tmp / "out", "/bronchoscope/pose_gt")
    assert s_gt.tolist() == stamps.tolist()
    diag = [m for _, _, _, m in read_messages(tmp / "out", ["/diagnostics"])]
    last = {kv.key: kv.value for kv in diag[-1].status[0].values} if diag else {}
    assert s_est.tolist() == stamps.tolist(), f"{len(s_est)} poses for {N} frames; diagnostics {last}"
    assert last.get("drops") == "0", last
    frame_ids = {m.header.frame_id for _, _, _, m in read_messages(tmp / "out", ["/bronchoscope/pose"])}
    assert frame_ids == {"ct_test"}
    # The offline runtime on the same frames: same poses (mm), same accuracy.
    loc = Localizer(model, PriorBundle.load(prior))
    T_off = np.stack([loc.step(prepare_image(f, loc.input_size)).T_ct_cam for f in rgbs])
    np.testing.assert_allclose(T_est, T_off, atol=1e-3)
    tree = PriorBundle.load(prior).tree
    on, off = summarize(T_est, T_gt, tree), summarize(T_off, T_gt, tree)
    assert on == pytest.approx(off, abs=1e-3)
    # metres in the bag: raw message values are the mm poses / 1000
    m = next(m for _, _, _, m in read_messages(tmp / "out", ["/bronchoscope/pose"]))
    assert m.pose.position.z == pytest.approx(T_off[0, 2, 3] / 1000.0, abs=1e-6)


def test_record_sigterm_closes_a_readable_bag_and_replay_rate(case):
    tmp = case[0]
    env = rf.ros_env()
    rec = py("-m", "bags.record", "/bronchoscope/pose_gt", "--out", str(tmp / "gt"), env=env)
    time.sleep(1.5)
    rep = subprocess.run([sys.executable, "-m", "bags.replay", str(tmp / "in"), "--topics", "/bronchoscope/pose_gt",
                          "--rate", "3", "--start-offset", "0.49", "--wait-subscribers", "15"], cwd=rf.REPO, env=env, capture_output=True,
                         text=True, timeout=60)
    assert rep.returncode == 0, rep.stderr
    time.sleep(0.5)
    rec.terminate()   # SIGTERM
    out = rec.communicate(timeout=20)[0]
    assert rec.returncode == 0, out
    n_expected = N - 15                      # frames 0..14 (< 0.49 s) skipped
    assert f"published {n_expected} messages" in rep.stdout, rep.stdout
    # Paced by log time / rate: frames 15..44 span 0.49..1.47 s of the bag -> 0.33 s at 3x (0.98 s at 1x).
    # Pacing never runs early, so 0.3 s is a hard floor; the ceiling, under the 0.98 s of 1x, leaves
    # 0.6 s for a loaded machine.
    seconds = float(re.search(r"published \d+ messages in ([\d.]+) s", rep.stdout).group(1))
    assert 0.3 <= seconds < 0.9, rep.stdout
    assert bag_topics(tmp / "gt")["/bronchoscope/pose_gt"][1] == n_expected
    assert not [p for p in tmp.iterdir() if p.name.startswith(".gt.partial")]


def test_replay_missing_bag_is_a_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "gabl_core.cli", "replay", str(tmp_path / "none")], cwd=rf.REPO,
                       env=rf.ros_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr, r.stderr


PUBLISH_BOTH = """
import time, rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Goals
rclpy.init()
node = rclpy.create_node("gabl_test_two_types")
pubs = [node.create_publisher(PoseStamped, "/gabl_test/pose", 10), node.create_publisher(Goals, "/gabl_test/goals", 10)]
t_end = time.monotonic() + 6
while time.monotonic() < t_end:
    pubs[0].publish(PoseStamped())
    pubs[1].publish(Goals())
    time.sleep(0.05)
"""


def test_record_skips_a_topic_it_cannot_write_and_keeps_the_others(tmp_path):
    """nav_msgs/msg/Goals is importable here but not in rosbags' Jazzy typestore: that topic is named and
    skipped, and the other topic's messages are kept (the whole recording used to be discarded). Beside it,
    a recorder with --max-messages 5 writes exactly 5 (what arrives after the limit is not written)."""
    env = rf.ros_env()
    pub = py("-c", PUBLISH_BOTH, env=env)
    five = py("-m", "bags.record", "/gabl_test/pose", "--out", str(tmp_path / "five"), "--max-messages", "5",
              "--duration", "5", env=env)
    try:
        rec = subprocess.run([sys.executable, "-m", "bags.record", "/gabl_test/pose", "/gabl_test/goals",
                              "--out", str(tmp_path / "bag"), "--duration", "4"], cwd=rf.REPO, env=env,
                             capture_output=True, text=True, timeout=60)
        five_out = five.communicate(timeout=30)[0]
    finally:
        for proc in (pub, five):
            proc.kill()
            proc.communicate()
    assert rec.returncode == 0, rec.stdout + rec.stderr
    assert "/gabl_test/goals: cannot record its type nav_msgs/msg/Goals" in rec.stdout, rec.stdout
    topics = bag_topics(tmp_path / "bag")
    assert set(topics) == {"/gabl_test/pose"} and topics["/gabl_test/pose"][1] > 0
    assert five.returncode == 0, five_out
    assert bag_topics(tmp_path / "five")["/gabl_test/pose"][1] == 5, five_out


PUBLISH_LATE = """
import time, rclpy
from geometry_msgs.msg import PoseStamped
from gabl_ros.conversions import qos
time.sleep(1.5)                  # after the recorder has subscribed
rclpy.init()
node = rclpy.create_node("gabl_test_late_camera")
pub = node.create_publisher(PoseStamped, "/bronchoscope/pose_gt", qos("best_effort", 10))
latched = node.create_publisher(PoseStamped, "/bronchoscope/pose", qos("reliable", 1, "transient_local"))
latched.publish(PoseStamped())   # once, before the recorder can have matched it
t_end = time.monotonic() + 4
while time.monotonic() < t_end:
    pub.publish(PoseStamped())
    time.sleep(0.05)
"""


SUBSCRIBE_LATCHED = """
import time, rclpy
from geometry_msgs.msg import PoseStamped
from gabl_ros.conversions import qos
rclpy.init()
node = rclpy.create_node("gabl_test_latched_subscriber")
got = []
node.create_subscription(PoseStamped, "/bronchoscope/pose", got.append, qos("reliable", 1, "transient_local"))
t_end = time.monotonic() + 12
while time.monotonic() < t_end and not got:
    rclpy.spin_once(node, timeout_sec=0.1)
print(f"latched messages: {len(got)}", flush=True)
"""


def test_record_matches_what_a_late_publisher_offers(tmp_path):
    """Known topics are subscribed before they have publishers; once they do, the recorder takes the QoS
    they offer: a best-effort publisher is recorded (a reliable subscription never matches it) and a
    latched message sent once is recorded too."""
    env = rf.ros_env()
    pub = py("-c", PUBLISH_LATE, env=env)
    try:
        rec = subprocess.run([sys.executable, "-m", "bags.record", "/bronchoscope/pose_gt", "/bronchoscope/pose",
                              "--out", str(tmp_path / "bag"), "--duration", "5"], cwd=rf.REPO, env=env,
                             capture_output=True, text=True, timeout=60)
    finally:
        pub.kill()
        pub.communicate()
    assert rec.returncode == 0, rec.stdout + rec.stderr
    topics = bag_topics(tmp_path / "bag")
    assert topics["/bronchoscope/pose_gt"][1] > 10, (topics, rec.stdout)
    assert topics["/bronchoscope/pose"][1] == 1, (topics, rec.stdout)
    # ... kept as latched in the bag, and replayed latched: a transient_local subscriber (which a volatile
    # publisher never matches) gets it
    assert latched_topics(tmp_path / "bag") == {"/bronchoscope/pose"}
    sub = py("-c", SUBSCRIBE_LATCHED, env=env)
    try:
        rep = subprocess.run([sys.executable, "-m", "bags.replay", str(tmp_path / "bag"), "--topics",
                              "/bronchoscope/pose", "--wait-subscribers", "15"], cwd=rf.REPO, env=env,
                             capture_output=True, text=True, timeout=60)
        got = sub.communicate(timeout=30)[0]
    finally:
        sub.kill()
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "latched messages: 1" in got, got


def test_replay_start_offset_past_the_end_is_a_clear_error(case):
    """It used to publish nothing, and with --loop re-read the bag for ever."""
    r = subprocess.run([sys.executable, "-m", "gabl_core.cli", "replay", str(case[0] / "in"), "--loop",
                        "--start-offset", "1000"], cwd=rf.REPO, env=rf.ros_env(), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "--start-offset 1000 s is past the end of" in r.stderr, r.stderr
    assert "s long)" in r.stderr and "Traceback" not in r.stderr
