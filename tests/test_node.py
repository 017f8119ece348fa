"""The localizer node in its own process over real DDS: outputs, bad input, bursts, resets, start errors."""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import ros_fixtures as rf
from gabl_core.prior.bundle import PriorBundle
from gabl_core.runtime import Localizer, prepare_image

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed: run `make setup`")

STAMP0 = 1_800_000_000_000_000_000
DT = 33_333_333


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    return rf.model_and_prior(tmp_path_factory.mktemp("node"))


@pytest.fixture(scope="module")
def node(assets):
    model, prior = assets
    proc = rf.NodeProcess(f"prior:={prior}", f"model:={model}", "diagnostics_period_s:=0.2", "path_length:=50")
    assert proc.wait_for("localizing on", 60), proc.output
    yield proc
    rc = proc.stop()
    assert rc == 0, f"the node did not end cleanly on SIGINT (rc {rc}):\n{proc.output}"
    assert "Traceback" not in proc.output, proc.output


class Client:
    """The test side: publishes frames, collects the node's outputs."""

    def __init__(self):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
        from nav_msgs.msg import Path as PathMsg
        from sensor_msgs.msg import CompressedImage, Image
        from std_msgs.msg import String
        from std_srvs.srv import Trigger
        from visualization_msgs.msg import Marker, MarkerArray

        from gabl_ros.conversions import qos
        from gabl_ros.entry import SpinThread
        rf.ros_env()
        rclpy.init()
        self.node = rclpy.create_node("gabl_test_client")
        self.pub = self.node.create_publisher(Image, "/bronchoscope/image_raw", qos("best_effort", 5))
        self.pub_c = self.node.create_publisher(CompressedImage, "/bronchoscope/image_raw/compressed", qos("best_effort", 5))
        self.poses, self.covs, self.branches, self.diag, self.paths, self.markers = [], [], [], {}, [], []
        self.branch_markers = []
        self.lock = threading.Lock()
        self._last_input, self._last_sent = None, 0.0
        sub = self.node.create_subscription
        sub(PoseStamped, "/bronchoscope/pose", lambda m: self.poses.append(m), qos("reliable", 100))
        sub(PoseWithCovarianceStamped, "/bronchoscope/pose_with_covariance", lambda m: self.covs.append(m), qos("reliable", 100))
        sub(String, "/bronchoscope/branch", lambda m: self.branches.append(m.data), qos("reliable", 100))
        sub(PathMsg, "/bronchoscope/path", lambda m: self.paths.append(m), qos("reliable", 10))
        sub(MarkerArray, "/bronchoscope/markers", lambda m: self.markers.append(m), qos("reliable", 1, "transient_local"))
        sub(Marker, "/bronchoscope/branch_marker", lambda m: self.branch_markers.append(m),
            qos("reliable", 1, "transient_local"))
        sub(DiagnosticArray, "/diagnostics", self._on_diag, qos("reliable", 10))
        self.reset = self.node.create_client(Trigger, "/localizer/reset")
        self.spin = SpinThread(self.node)

    def _on_diag(self, msg):
        for st in msg.status:
            if st.name == "gabl_ros: localizer":
                self.diag = {kv.key: kv.value for kv in st.values}

    def wait(self, cond, timeout=10.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if cond():
                return True
            time.sleep(0.02)
        return cond()

    def connected(self) -> bool:
        return self.wait(lambda: self.pub.get_subscription_count() > 0 and self.pub_c.get_subscription_count() > 0
                         and self.node.count_publishers("/bronchoscope/pose") > 0, 30)

    def image(self, rgb, stamp_ns, encoding="rgb8", step=None, data=None, height=None, width=None):
        from sensor_msgs.msg import Image

        from gabl_ros.conversions import ns_to_stamp
        msg = Image(height=rgb.shape[0] if height is None else height, width=rgb.shape[1] if width is None else width,
                    encoding=encoding, step=rgb.shape[1] * 3 if step is None else step)
        msg.header.stamp, msg.header.frame_id = ns_to_stamp(stamp_ns), "camera"
        msg.data = rgb.tobytes() if data is None else data
        return msg

    def _input(self, name: str) -> None:
        """The node takes one input at a time (image_transport:=auto): on a change of input, wait until
        the other has been silent for the node's switch time."""
        from gabl_ros.localizer import AUTO_SWITCH_S
        if self._last_input not in (None, name):
            time.sleep(max(0.0, self._last_sent + AUTO_SWITCH_S + 0.3 - time.monotonic()))
        self._last_input, self._last_sent = name, time.monotonic()

    def send(self, rgb, stamp_ns, **kw):
        self._input("raw")
        self.pub.publish(self.image(rgb, stamp_ns, **kw))

    def send_jpeg(self, data: bytes, stamp_ns):
        from sensor_msgs.msg import CompressedImage

        from gabl_ros.conversions import ns_to_stamp
        msg = CompressedImage(format="jpeg", data=data)
        msg.header.stamp = ns_to_stamp(stamp_ns)
        self._input("compressed")
        self.pub_c.publish(msg)

    def reset_state(self):
        from std_srvs.srv import Trigger
        assert self.reset.wait_for_service(10.0)
        res = self.reset.call_async(Trigger.Request())
        assert self.wait(lambda: res.done(), 5) and res.result().success

    def stamps(self) -> list[int]:
        from gabl_ros.conversions import stamp_to_ns
        return [stamp_to_ns(m.header.stamp) for m in list(self.poses)]

    def close(self):
        ended = self.spin.close()
        rclpy.try_shutdown()
        assert ended, "the client's executor thread did not end in 5 s"


@pytest.fixture(scope="module")
def client(node):
    c = Client()
    assert c.connected(), "no DDS connection between the test and the node:\n" + node.output
    # Matching is not symmetric in time: send until the node answers, then start from a clean state.
    rgb = rf.frames(1, seed=9)[0]
    assert c.wait(lambda: c.send(rgb, STAMP0 - 10 * DT) or c.wait(lambda: c.poses, 0.1), 20), node.output
    c.reset_state()
    yield c
    c.close()


def offline(model, prior, rgbs) -> np.ndarray:
    """The same frames through the runtime in this process -> [N, 4, 4] mm."""
    loc = Localizer(model, PriorBundle.load(prior))
    return np.stack([loc.step(prepare_image(f, loc.input_size)).T_ct_cam for f in rgbs])


def pose_stamp_ns(msg) -> int:
    from gabl_ros.conversions import stamp_to_ns
    return stamp_to_ns(msg.header.stamp)


def pose_mm(msg) -> np.ndarray:
    from bags.io import pose_from_msg_m_to_mm
    return pose_from_msg_m_to_mm(msg.pose)


def send_in_step(client, rgbs, stamps, timeout=5.0):
    """Send each frame once the previous one has its pose.

    The node drops frames that arrive while it is busy (by design, see the burst test), so a
    test that needs every frame processed in order must not depend on the machine keeping up.
    """
    for f, s in zip(rgbs, stamps):
        client.send(f, int(s))
        assert client.wait(lambda: int(s) in client.stamps()[-3:], timeout), f"frame {int(s)} got no pose in {timeout} s"


def test_outputs_match_offline_runtime(node, client, assets):
    client.reset_state()
    rgbs = rf.frames(20, seed=1)
    stamps = STAMP0 + np.arange(20) * DT
    n0 = len(client.poses)
    send_in_step(client, rgbs, stamps)
    assert client.wait(lambda: len(client.poses) >= n0 + 20), f"{len(client.poses) - n0} of 20 poses"
    got = client.poses[n0:n0 + 20]
    assert client.stamps()[n0:n0 + 20] == stamps.tolist()
    assert {m.header.frame_id for m in got} == {"ct"}
    T = np.stack([pose_mm(m) for m in got])
    np.testing.assert_allclose(T, offline(*assets, rgbs), atol=1e-3)   # 1 um: float32 model, metres in the message
    # metres, not mm: the fixture airway spans ~100 mm, so positions are within 0.2 m
    assert np.abs([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in got]).max() < 0.2
    assert client.wait(lambda: len(client.covs) >= n0 + 20 and len(client.branches) >= n0 + 20)
    cov = np.asarray(client.covs[-1].pose.covariance).reshape(6, 6)
    assert np.all(np.diag(cov) > 0) and cov[0, 0] < 1.0    # m^2
    # the diagnostics name the last pose's position sigma (mm per axis) from that covariance
    sigma = 1e3 * np.sqrt(np.trace(cov[:3, :3]) / 3)
    assert client.wait(lambda: abs(float(client.diag.get("position_sigma_mm", "nan")) - sigma) < 0.01, 3), client.diag
    assert client.branches[-1] in {"trachea", "right main bronchus", "left main bronchus"}
    assert client.wait(lambda: client.paths and 0 < len(client.paths[-1].poses) <= 50)
    assert client.wait(lambda: client.markers, 5), "no latched markers"
    assert {m.ns for m in client.markers[-1].markers} == {"centerline", "anchors"}
    assert len(client.markers) == 1, "the static markers are published once"
    # the current branch on its own latched topic, a few points, not the whole tree again
    assert client.wait(lambda: client.branch_markers and client.branch_markers[-1].ns == "current_branch", 5)
    assert client.branch_markers[-1].header.frame_id == "ct" and len(client.branch_markers[-1].points) >= 2


def test_the_path_is_published_at_its_rate_not_with_every_pose(node, client):
    """path_rate_hz (2 Hz by default) by image stamps: 30 frames 1/30 s apart -> paths with frame 0 and
    with the first frame >= 0.5 s later (frame 16: 15 * DT is 5 ns short), each ending with that frame's pose;
    a reset starts the path (and its clock) anew."""
    client.reset_state()
    stamps = STAMP0 + 10**10 + np.arange(30) * DT
    n0 = len(client.paths)
    send_in_step(client, rf.frames(30, seed=3), stamps)
    assert client.wait(lambda: len(client.paths) >= n0 + 2)
    time.sleep(0.3)                      # nothing more is on its way
    got = client.paths[n0:]
    ends = [pose_stamp_ns(m.poses[-1]) for m in got]
    assert ends == [int(stamps[0]), int(stamps[16])] and [len(m.poses) for m in got] == [1, 17]
    assert [pose_stamp_ns(m) for m in got] == ends


def test_compressed_jpeg_and_png(node, client):
    n0 = len(client.poses)
    rgb = rf.frames(1, seed=2)[0]
    ok, jpg = cv2.imencode(".jpg", rgb[..., ::-1])
    client.send_jpeg(jpg.tobytes(), STAMP0 + 100 * DT)
    assert client.wait(lambda: len(client.poses) > n0), node.output[-2000:]
    assert client.stamps()[-1] == STAMP0 + 100 * DT


BAD_KINDS = ["unknown_encoding", "short_data", "zero_size", "corrupt_jpeg", "bad_step"]


@pytest.mark.parametrize("bad", BAD_KINDS)
def test_bad_frames_are_skipped_and_node_keeps_running(node, client, bad):
    rgb = rf.frames(1, seed=3)[0]
    base = STAMP0 + (200 + 10 * BAD_KINDS.index(bad)) * DT
    client.wait(lambda: "bad_frames" in client.diag, 5)
    bad0 = int(client.diag.get("bad_frames", 0))
    n0 = len(client.poses)
    if bad == "unknown_encoding":
        client.send(rgb, base, encoding="yuv422_yuy2")
    elif bad == "short_data":
        client.send(rgb, base, data=rgb.tobytes()[: rgb.size // 2])
    elif bad == "zero_size":
        client.send(rgb, base, data=b"", height=0, width=0, step=0)
    elif bad == "bad_step":
        client.send(rgb, base, step=10)
    else:
        ok, jpg = cv2.imencode(".jpg", rgb)
        client.send_jpeg(jpg.tobytes()[: len(jpg) // 2], base)
    assert client.wait(lambda: int(client.diag.get("bad_frames", 0)) > bad0, 5), client.diag
    if bad == "corrupt_jpeg":          # the next good frame (on the same input) still gets its pose
        client.send_jpeg(cv2.imencode(".jpg", rgb)[1].tobytes(), base + DT)
    else:
        client.send(rgb, base + DT)
    assert client.wait(lambda: len(client.poses) > n0), node.output[-2000:]
    assert client.stamps()[-1] == base + DT and node.alive()
    assert "skipping a bad frame" in node.output


def test_burst_drops_are_counted_no_backlog(node, client):
    rgbs = rf.frames(8, seed=4)
    client.wait(lambda: "drops" in client.diag, 5)
    time.sleep(0.5)   # the diagnostics (every 0.2 s) now include the frames of the tests before
    frames0, drops0, bad0 = (int(client.diag[k]) for k in ("frames", "drops", "bad_frames"))
    rss0 = node.rss_mb()
    n = 300
    base = STAMP0 + 10_000 * DT
    t0 = time.monotonic()
    for i in range(n):   # 300 fps = 10x the camera rate, for 1 s
        client.send(rgbs[i % 8], base + i * DT // 10)
        time.sleep(max(0.0, t0 + (i + 1) / 300 - time.monotonic()))
    last = base + (n - 1) * DT // 10
    # No backlog: the newest frame is processed right after the burst, not a queue of old ones.
    assert client.wait(lambda: last in client.stamps()[-3:], 2.0), "the last frame of the burst got no pose in 2 s"
    t_done = time.monotonic()

    def balance():
        d = client.diag
        got, dropped, bad = int(d["frames"]) - frames0, int(d["drops"]) - drops0, int(d["bad_frames"]) - bad0
        processed = sum(1 for s in client.stamps() if base <= s <= last)
        return got >= n // 2 and bad == 0 and processed + dropped == got, (processed, dropped, bad, got, node.output[-1500:])
    # Every frame received was either processed or counted as dropped (the diagnostics lag 0.2 s).
    assert client.wait(lambda: balance()[0], 3), balance()[1]
    assert t_done - t0 < 3.5
    assert node.rss_mb() - rss0 < 30, "memory grew during the burst"


def test_time_going_back_resets_state_and_reset_service(node, client, assets):
    rgbs = rf.frames(6, seed=5)
    client.wait(lambda: "resets" in client.diag, 5)
    resets0 = int(client.diag["resets"])
    base = STAMP0 + 50_000 * DT
    n0 = len(client.poses)
    send_in_step(client, rgbs, base + np.arange(6) * DT)
    assert client.wait(lambda: len(client.poses) >= n0 + 6)
    # A looped bag: the stamps start again from an earlier time.
    back = base - 1000 * DT + np.arange(6) * DT
    send_in_step(client, rgbs, back)
    assert client.wait(lambda: len(client.poses) >= n0 + 12), node.output[-3000:]
    assert client.wait(lambda: int(client.diag["resets"]) == resets0 + 1, 3), client.diag
    T_fresh = offline(*assets, rgbs)      # what a localizer that starts at this frame outputs
    np.testing.assert_allclose(np.stack([pose_mm(m) for m in client.poses[n0 + 6:n0 + 12]]), T_fresh, atol=1e-3)
    client.reset_state()    # ~/reset (std_srvs/Trigger)
    send_in_step(client, rgbs[:1], [back[-1] + DT])
    assert client.wait(lambda: int(client.diag["resets"]) == resets0 + 2, 3), client.diag
    assert node.alive()


def test_an_initial_pose_is_tracked_from_and_one_in_another_frame_is_ignored(node, client, assets):
    """/initialpose (geometry_msgs/PoseWithCovarianceStamped, as RViz's 2D Pose Estimate sends it) in frame 'ct':
    the next frame's pose is what Localizer.set_pose with that pose, then step, gives offline. One in another frame
    is ignored with the fix, and the node goes on."""
    from geometry_msgs.msg import PoseWithCovarianceStamped

    from gabl_ros.conversions import covariance_to_si, pose_msg, qos
    model, prior = assets
    pub = client.node.create_publisher(PoseWithCovarianceStamped, "/initialpose", qos("reliable", 1))
    assert client.wait(lambda: pub.get_subscription_count() > 0, 10)
    bundle = PriorBundle.load(prior)
    given = bundle.anchor_poses[len(bundle.anchor_poses) // 2].copy()
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id, msg.pose.pose = "ct", pose_msg(given)
    cov_mm = np.diag([4.0, 4.0, 9.0, 1e-3, 1e-3, 2e-3])
    msg.pose.covariance = [float(v) for v in covariance_to_si(cov_mm).reshape(-1)]
    rgbs = rf.frames(2, seed=11)
    client.reset_state()
    n_seen = node.output.count("initial pose received")
    pub.publish(msg)
    assert client.wait(lambda: node.output.count("initial pose received") > n_seen, 5), node.output[-2000:]
    n0 = len(client.poses)
    send_in_step(client, rgbs, STAMP0 + 70_000 * DT + np.arange(2) * DT)
    assert node.wait_for("tracking from the initial pose", 5), node.output[-2000:]
    loc = Localizer(model, bundle)
    loc.set_pose(pose_mm(msg.pose), cov_mm)
    want = [loc.step(prepare_image(f, loc.input_size)) for f in rgbs]
    np.testing.assert_allclose(np.stack([pose_mm(m) for m in client.poses[n0:n0 + 2]]),
                               np.stack([w.T_ct_cam for w in want]), atol=1e-3)
    # The given covariance came through in mm^2: the first frame's published one is what set_pose's gives offline.
    cov = next(m for m in client.covs if pose_stamp_ns(m) == int(STAMP0 + 70_000 * DT))
    assert want[0].mode == "track"   # so its covariance is the given one plus the tracker's offset variance
    np.testing.assert_allclose(np.asarray(cov.pose.covariance).reshape(6, 6), covariance_to_si(want[0].covariance),
                               rtol=1e-6, atol=1e-12)
    msg.header.frame_id = "map"
    pub.publish(msg)
    assert node.wait_for("ignoring an initial pose in frame 'map'", 5) and node.alive()
    client.node.destroy_publisher(pub)


def test_a_frame_sent_on_both_inputs_is_localized_once(node, client):
    """A driver publishing image_raw and image_raw/compressed sends each frame twice; under
    image_transport:=auto the node takes one input, so each frame is one step of the causal model."""
    from gabl_ros.conversions import ns_to_stamp
    from sensor_msgs.msg import CompressedImage
    client.wait(lambda: "other_input_frames" in client.diag, 5)
    other0 = int(client.diag["other_input_frames"])
    rgbs = rf.frames(5, seed=7)
    stamps = STAMP0 + 60_000 * DT + np.arange(5) * DT
    n0 = len(client.poses)
    for rgb, st in zip(rgbs, stamps):
        client.send(rgb, int(st))
        jpeg = CompressedImage(format="jpeg", data=cv2.imencode(".jpg", rgb[..., ::-1])[1].tobytes())
        jpeg.header.stamp = ns_to_stamp(int(st))
        client.pub_c.publish(jpeg)     # the same frame, at once, on the other input
        assert client.wait(lambda: int(st) in client.stamps()[-3:], 5)
    assert client.wait(lambda: int(client.diag["other_input_frames"]) >= other0 + 5, 3), client.diag
    time.sleep(0.3)
    assert client.stamps()[n0:] == stamps.tolist()     # one pose per frame, none twice


def test_zero_stamps_are_stamped_on_receipt(node, client):
    rgb = rf.frames(1, seed=8)[0]
    n0 = len(client.poses)
    t0 = time.time_ns()
    client.send(rgb, 0)
    assert client.wait(lambda: len(client.poses) > n0), node.output[-2000:]
    assert t0 - 10**9 < client.stamps()[-1] < time.time_ns()
    assert node.wait_for("zero header stamp", 5)
    client.reset_state()


def test_parameters_are_read_only(node, client):
    """Read once at start-up: setting one at run time is refused, not accepted and ignored."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    cli = client.node.create_client(SetParameters, "/localizer/set_parameters")
    assert cli.wait_for_service(10.0)
    req = SetParameters.Request(parameters=[Parameter(name="fusion_base_mm", value=ParameterValue(
        type=ParameterType.PARAMETER_DOUBLE, double_value=5.0))])
    res = cli.call_async(req)
    assert client.wait(lambda: res.done(), 5)
    assert not res.result().results[0].successful and "read-only" in res.result().results[0].reason


def test_image_transport_raw_or_compressed_subscribes_to_that_input_alone(assets, client):
    model, prior = assets
    topics = {"raw": "/gabl_test/raw", "compressed": "/gabl_test/raw/compressed"}
    for transport in ("raw", "compressed"):
        proc = rf.NodeProcess(f"prior:={prior}", f"model:={model}", f"image_transport:={transport}",
                              f"image_topic:={topics['raw']}", f"compressed_topic:={topics['compressed']}")
        try:
            assert proc.wait_for(f"localizing on {topics[transport]} with", 60), proc.output
            other = topics["compressed" if transport == "raw" else "raw"]
            assert client.wait(lambda: client.node.count_subscribers(topics[transport]) == 1, 10)
            assert client.node.count_subscribers(other) == 0
        finally:
            assert proc.stop() == 0, proc.output
    rc, out = _start_error(f"prior:={prior}", f"model:={model}", "image_transport:=h264")
    assert rc == 2 and "image_transport is 'h264'" in out and "auto, raw, compressed" in out, out


def _start_error(*params, timeout=60):
    proc = rf.NodeProcess(*params)
    try:
        proc.proc.wait(timeout)
    finally:
        proc.stop()
    return proc.proc.returncode, proc.output


def test_images_lost_on_the_way_are_counted(node, client):
    """HD frames under best effort: what the node received plus what DDS reports lost is what was sent,
    and a large loss is named once with its fix (here, on UDP loopback, most 2.7 MB frames lose a fragment)."""
    from rclpy.serialization import serialize_message
    n, base = 20, STAMP0 + 10**12
    client.wait(lambda: "lost_in_transport" in client.diag, 5)
    frames0, lost0 = int(client.diag["frames"]), int(client.diag["lost_in_transport"])
    hd = np.random.default_rng(3).integers(0, 256, (720, 1280, 3), dtype=np.uint8)
    client._input("raw")
    for i in range(n):
        client.pub.publish(serialize_message(client.image(hd, base + i * DT)))
        time.sleep(0.05)
    seen = lambda: int(client.diag["frames"]) - frames0 + int(client.diag["lost_in_transport"]) - lost0  # noqa: E731
    assert client.wait(lambda: seen() >= n - 2, 10), (client.diag, node.output[-2000:])
    assert seen() <= n
    if int(client.diag["lost_in_transport"]) - lost0 >= 10:
        assert node.wait_for("image messages were lost on the way", 5), node.output[-2000:]
        assert "fastdds_large_images.xml" in node.output and "qos_reliability:=reliable" in node.output


def test_losses_on_the_input_not_taken_are_not_counted(assets):
    """image_transport:=auto: once the node takes the raw input, DDS losses reported on the compressed one
    (the same frames, not taken) are not counted; the raw input's are, and a large loss is named once.
    The node's own count handler, called as its message_lost callback would call it: rclpy's loss status
    cannot be made with counts, and DDS cannot be made to lose frames on one input alone."""
    import subprocess
    import sys
    model, prior = assets
    code = ("import rclpy, numpy as np; from rclpy.parameter import Parameter; from sensor_msgs.msg import Image\n"
            "from gabl_ros.localizer import _load_node_class\nrclpy.init()\ntry:\n"
            f"    n = _load_node_class()(parameter_overrides=[Parameter('prior', value={str(prior)!r}), "
            f"Parameter('model', value={str(model)!r})])\n"
            "    m = Image(height=128, width=128, encoding='rgb8', step=384, data=bytes(128 * 384))\n"
            "    n._on_image(m, 'raw')\n"
            "    n._count_lost(50, 'compressed')\n    print('after compressed:', n.stats.lost)\n"
            "    n._count_lost(4, 'raw')\n    print('after raw:', n.stats.lost)\n"
            "    n._count_lost(8, 'raw')\n    n._count_lost(20, 'raw')\n    print('total:', n.stats.lost)\n"
            "    n.destroy_node()\n"
            "finally:\n    rclpy.try_shutdown()\n")
    env = rf.ros_env()   # another domain: this node must not join the module's running node's graph
    env["ROS_DOMAIN_ID"] = str((int(env["ROS_DOMAIN_ID"]) + 2 - 20) % 181 + 20)
    r = subprocess.run([sys.executable, "-c", code], cwd=rf.REPO, env=env, capture_output=True, text=True, timeout=60)
    assert "after compressed: 0\nafter raw: 4\ntotal: 32\n" in r.stdout and "Traceback" not in r.stderr, r.stdout + r.stderr
    log = r.stdout + r.stderr
    assert log.count("image messages were lost on the way") == 1 and "12 of 13 image messages" in log, log


def test_the_tests_dds_maps_no_shared_memory(node, client):
    """Fast DDS runs on UDP loopback alone here (ros_fixtures.ros_env): neither the node's process nor
    this one maps a Fast DDS shared-memory segment (with the LOCALHOST range both would)."""
    for pid in (node.proc.pid, os.getpid()):
        maps = Path(f"/proc/{pid}/maps").read_text()
        assert "/dev/shm/fastrtps" not in maps, f"process {pid} maps Fast DDS shared memory"


def test_missing_prior_is_a_clear_error():
    rc, out = _start_error()
    assert rc == 2 and "the parameter 'prior' is required" in out and "Traceback" not in out, out


def test_missing_model_and_mismatched_prior_are_clear_errors(assets, tmp_path):
    model, prior = assets
    rc, out = _start_error(f"prior:={prior}", f"model:={tmp_path / 'nope'}")
    assert rc == 2 and "does not exist" in out and "Traceback" not in out, out
    assert "-p model:=MODEL_DIR" in out and "--model" not in out, out    # a node's fix, not gabl's option
    rc, out = _start_error(f"prior:={prior.parent}", f"model:={model}")
    assert rc == 2 and "is a folder; a prior bundle is an .npz file" in out and "Traceback" not in out, out
    rc, out = _start_error(f"prior:={tmp_path / 'none.npz'}", f"model:={model}")
    assert rc == 2 and "prior bundle" in out and "does not exist" in out, out
    b = PriorBundle.load(prior)
    b.anchor_depths = b.anchor_depths[:, :-2, :-2].copy()   # made for another depth size
    other = b.save(tmp_path / "other.npz")
    rc, out = _start_error(f"prior:={other}", f"model:={model}")
    assert rc == 2 and "rebuild the prior" in out and "Traceback" not in out, out


def test_out_of_range_parameter_is_a_clear_error(assets):
    model, prior = assets
    rc, out = _start_error(f"prior:={prior}", f"model:={model}", "frame_queue:=0")
    assert rc == 2 and "parameter 'frame_queue' is out of its range [1, 1000]" in out and "Traceback" not in out, out


def test_parameter_of_the_wrong_type_is_a_clear_error(assets):
    """Overrides given to the node directly (a node embedded in another program); on the command line
    rcl keeps config/localizer.yaml's value for a mistyped -p (documented in the README)."""
    import subprocess
    import sys
    model, prior = assets
    code = ("import rclpy; from rclpy.parameter import Parameter; from gabl_ros.localizer import _load_node_class\n"
            "from gabl_core.errors import GablError\nrclpy.init()\n"
            f"try:\n    _load_node_class()(parameter_overrides=[Parameter('prior', value={str(prior)!r}), "
            "Parameter('threads', value='abc')])\nexcept GablError as e:\n    print('error:', e)\n"
            "finally:\n    rclpy.try_shutdown()\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=rf.REPO, env=rf.ros_env(), capture_output=True,
                       text=True, timeout=60)
    assert "error: parameter 'threads' must be of type int" in r.stdout and "Traceback" not in r.stderr, r.stdout + r.stderr


def test_yaml_config_lists_every_parameter_with_its_default():
    import yaml

    from gabl_ros.localizer import PARAMS
    conf = yaml.safe_load((rf.REPO / "config" / "localizer.yaml").read_text())["/**"]["ros__parameters"]
    assert conf == {name: default for name, (default, _, _) in PARAMS.items()}


def test_anchor_filter_parameters_reach_the_localizer(assets):
    """anchor_filter:=false gives the paper's argmax detector; the filter's numbers are passed through, and
    photometric_weight (0: the match off), photometric_roll, the covariance's spread and scales, the depth match's
    and the wall alignment's numbers."""
    import subprocess
    import sys
    model, prior = assets
    code = ("import rclpy; from rclpy.parameter import Parameter; from gabl_ros.localizer import _load_node_class\n"
            "rclpy.init()\n"
            "try:\n"
            "    for extra in ([Parameter('anchor_filter', value=False), Parameter('photometric_weight', value=0.0)], "
            "[Parameter('anchor_filter_sigma_mm', value=3.5), Parameter('anchor_filter_jump_prob', value=0.2), "
            "Parameter('covariance_spread', value=False), Parameter('covariance_translation_scale', value=2.5), "
            "Parameter('covariance_rotation_scale', value=3.5), "
            "Parameter('photometric_weight', value=4.5), Parameter('photometric_roll', value=False), "
            "Parameter('depth_match_tau', value=12.5), Parameter('depth_match_roll', value=True), "
            "Parameter('depth_match_views_only', value=False), Parameter('depth_match_offset_invariance', value=0.5), "
            "Parameter('wall_align', value=False), Parameter('wall_align_switch_margin_mm', value=0.7), "
            "Parameter('wall_align_max_depth_mm', value=45.0), Parameter('wall_align_predict_motion', value=True), "
            "Parameter('wall_align_axis_gain', value=0.25)]):\n"
            f"        n = _load_node_class()(parameter_overrides=[Parameter('prior', value={str(prior)!r}), "
            f"Parameter('model', value={str(model)!r})] + extra)\n"
            "        f = n.loc.anchor_filter\n"
            "        m = n.loc.photometric\n"
            "        print('filter:', None if f is None else (f.conf.sigma_mm, f.conf.jump_prob), None if m is None else (m.conf.weight, m.conf.roll), n.loc.covariance.spread, n.loc.covariance.translation_scale, n.loc.covariance.rotation_scale, n.loc.depth_config.tau, n.loc.depth_config.roll, n.loc.depth_config.views_only, n.loc.depth_config.offset_invariance, n.loc.wall_config.enabled, n.loc.wall_config.switch_margin_mm, n.loc.wall_config.max_depth_mm, n.loc.wall_config.predict_motion, n.loc.wall_config.axis_gain)\n"
            "        n.destroy_node()\n"
            "finally:\n    rclpy.try_shutdown()\n")
    # Another domain: these nodes share the name of the module's running node, and must not join its graph.
    env = rf.ros_env()
    env["ROS_DOMAIN_ID"] = str((int(env["ROS_DOMAIN_ID"]) + 1 - 20) % 181 + 20)
    r = subprocess.run([sys.executable, "-c", code], cwd=rf.REPO, env=env, capture_output=True,
                       text=True, timeout=60)
    assert ("filter: None None True 2.0 1.414 3.0 False True 0.0 True 0.3 100.0 False 0.0\n"
            "filter: (3.5, 0.2) (4.5, False) False 2.5 3.5 12.5 True False 0.5 False 0.7 45.0 True 0.25\n"
            in r.stdout) and "Traceback" not in r.stderr, r.stdout + r.stderr


def test_the_tf_child_is_the_images_frame(assets):
    """publish_tf:=true with camera_frame_id '' (the default): the transform's child is each image's
    header.frame_id ('bronchoscope' for an image without one); a set camera_frame_id wins. tf2_ros comes
    with a system ROS only, so a stand-in broadcaster records what the node sends."""
    import subprocess
    import sys
    model, prior = assets
    code = ("import sys, types, numpy as np, rclpy\nfrom rclpy.parameter import Parameter\n"
            "sent = []\nfake = types.ModuleType('tf2_ros')\n"
            "class TransformBroadcaster:\n    def __init__(self, node): pass\n"
            "    def sendTransform(self, t): sent.append((t.header.frame_id, t.child_frame_id))\n"
            "fake.TransformBroadcaster = TransformBroadcaster\nsys.modules['tf2_ros'] = fake\n"
            "from gabl_ros.localizer import _load_node_class\nrclpy.init()\ntry:\n"
            "    for cam in ('', 'scope_optical'):\n"
            f"        n = _load_node_class()(parameter_overrides=[Parameter('prior', value={str(prior)!r}), "
            f"Parameter('model', value={str(model)!r}), Parameter('publish_tf', value=True), "
            "Parameter('camera_frame_id', value=cam)])\n"
            "        res = n.loc.step(np.zeros((*n.input_size, 3), np.uint8))\n"
            "        n._publish(res, 1_000_000_000, 'camera')\n        n._publish(res, 1_100_000_000, '')\n"
            "        n.destroy_node()\n"
            "    print('sent', sent)\nfinally:\n    rclpy.try_shutdown()\n")
    env = rf.ros_env()   # another domain: these nodes share the name of the module's running node
    env["ROS_DOMAIN_ID"] = str((int(env["ROS_DOMAIN_ID"]) + 2 - 20) % 181 + 20)
    r = subprocess.run([sys.executable, "-c", code], cwd=rf.REPO, env=env, capture_output=True, text=True, timeout=60)
    want = [("ct", "camera"), ("ct", "bronchoscope"), ("ct", "scope_optical"), ("ct", "scope_optical")]
    assert f"sent {want}" in r.stdout and "Traceback" not in r.stderr, r.stdout + r.stderr
