"""bags/io.py: MCAP round trips read back by rosbags and by mcap-ros2-support."""
from __future__ import annotations

import numpy as np
import pytest

from bags.io import BagError, BagWriter, bag_topics, mcap_files, read_messages, read_poses, read_raw
from gabl_core.camera import Intrinsics
from gabl_core.geometry import look_at

STAMP0 = 1_700_000_000_123_456_789
DT = 33_333_333


def _poses(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    eye = rng.normal(size=(n, 3)) * 50.0
    return look_at(eye, eye + rng.normal(size=(n, 3)) + np.array([0, 0, 5.0]), rng.uniform(-3, 3, n))


def _write(path, n=4):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (n, 30, 40, 3), dtype=np.uint8)
    T = _poses(n)
    with BagWriter(path) as bag:
        bag.write_camera_info("/bronchoscope/camera_info", STAMP0, Intrinsics.snrlab(), "camera")
        for i in range(n):
            bag.write_image("/bronchoscope/image_raw", STAMP0 + i * DT, rgb[i], "camera")
            bag.write_compressed("/bronchoscope/image_raw/compressed", STAMP0 + i * DT, b"\xff\xd8 not really", "camera")
            bag.write_pose("/bronchoscope/pose_gt", STAMP0 + i * DT, T[i], "ct")
    return rgb, T


def test_round_trip_rosbags(tmp_path):
    bag = tmp_path / "bag"
    rgb, T = _write(bag)
    assert sorted(p.name for p in bag.iterdir()) == ["bag.mcap", "metadata.yaml"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "staging folder left behind"
    topics = bag_topics(bag)
    assert topics["/bronchoscope/image_raw"] == ("sensor_msgs/msg/Image", 4)
    stamps, P = read_poses(bag, "/bronchoscope/pose_gt")
    np.testing.assert_array_equal(stamps, STAMP0 + np.arange(4) * DT)
    np.testing.assert_allclose(P, T, atol=1e-9)
    images = list(read_messages(bag, ["/bronchoscope/image_raw"]))
    for i, (topic, msgtype, log_ns, msg) in enumerate(images):
        assert log_ns == STAMP0 + i * DT and msg.encoding == "rgb8" and msg.step == 40 * 3
        np.testing.assert_array_equal(np.asarray(msg.data).reshape(30, 40, 3), rgb[i])
    # The .mcap file alone is readable too.
    assert len(list(read_messages(mcap_files(bag)[0], ["/bronchoscope/pose_gt"]))) == 4


def test_round_trip_mcap_ros2(tmp_path):
    from mcap_ros2.reader import read_ros2_messages
    bag = tmp_path / "bag"
    _, T = _write(bag)
    msgs = list(read_ros2_messages(str(mcap_files(bag)[0]), topics=["/bronchoscope/pose_gt"]))
    assert len(msgs) == 4
    p = msgs[2].ros_msg.pose.position
    # metres in the bag, mm inside
    np.testing.assert_allclose([p.x, p.y, p.z], T[2, :3, 3] / 1000.0, atol=1e-12)
    assert msgs[2].ros_msg.header.frame_id == "ct"
    info = next(iter(read_ros2_messages(str(mcap_files(bag)[0]), topics=["/bronchoscope/camera_info"])))
    assert list(info.ros_msg.k)[0] == pytest.approx(127.0)


def test_exists_and_abort(tmp_path):
    bag = tmp_path / "bag"
    _write(bag)
    with pytest.raises(BagError, match="exists"):
        BagWriter(bag)
    other = tmp_path / "other"
    with pytest.raises(RuntimeError):
        with BagWriter(other) as w:
            w.write_pose("/p", 1, np.eye(4))
            raise RuntimeError("interrupted mid-write")
    assert not other.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    with pytest.raises(BagError, match="does not exist"):
        list(read_messages(tmp_path / "missing"))
    # --overwrite replaces a bag, never a folder of something else (or a file)
    with BagWriter(bag, overwrite=True) as w:
        w.write_pose("/p", 2, np.eye(4))
    assert bag_topics(bag) == {"/p": ("geometry_msgs/msg/PoseStamped", 1)}
    (home := tmp_path / "home").mkdir()
    (home / "notes.txt").write_text("mine")
    (tmp_path / "file").write_text("mine")
    for victim, why in ((home, "holds notes.txt"), (tmp_path / "file", "is not a folder")):
        with pytest.raises(BagError, match=f"{why}: not a rosbag2 bag, so --overwrite will not delete it"):
            BagWriter(victim, overwrite=True)
    assert (home / "notes.txt").read_text() == "mine" and (tmp_path / "file").read_text() == "mine"
    with pytest.raises(BagError, match="no topic"):
        list(read_messages(bag, ["/nope"]))


def test_a_damaged_bag_is_a_bag_error_naming_it(tmp_path):
    bag = tmp_path / "bag"
    _write(bag, n=8)
    f = mcap_files(bag)[0]
    data = bytearray(f.read_bytes())
    data[100:116] = b"\xff" * 16       # inside the first records
    f.write_bytes(bytes(data))
    with pytest.raises(BagError, match=f"{bag} (is damaged|is not a readable)"):
        list(read_raw(bag))

