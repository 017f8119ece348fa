"""The localizer's command line without a running graph: --help, arguments that are not ROS's, the
default params file under the user's -p, and the TF child frame."""
from __future__ import annotations

import subprocess
import sys

import pytest

import ros_fixtures as rf
from gabl_ros.localizer import PARAMS, camera_frame, default_params_file, non_ros_args, with_default_params


@pytest.mark.parametrize("argv", [["--help"], ["-h"], ["--ros-args", "-p", "prior:=x.npz", "--", "--help"]])
def test_help_prints_the_parameters_and_exits_0(argv):
    r = subprocess.run([sys.executable, "-m", "gabl_ros.localizer", *argv], cwd=rf.REPO, env=rf.ros_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == "", r.stdout + r.stderr
    out = r.stdout
    assert out.startswith("usage: localizer") and "--ros-args -p NAME:=VALUE" in out
    assert str(default_params_file()) in out
    for name, (_, desc, _) in PARAMS.items():
        assert f"  {name} = " in out and desc.split()[0] in out, name
    assert "frame_queue = 1  [1, 1000]" in out


def test_other_arguments_are_a_clear_error():
    r = subprocess.run([sys.executable, "-m", "gabl_ros.localizer", "--prior", "x.npz"], cwd=rf.REPO,
                       env=rf.ros_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "unrecognized arguments: --prior x.npz" in r.stderr and "-p NAME:=VALUE" in r.stderr, r.stderr


def test_non_ros_args_are_those_outside_ros_args():
    assert non_ros_args([]) == []
    assert non_ros_args(["--ros-args", "-p", "a:=1", "--params-file", "f.yaml"]) == []
    assert non_ros_args(["x", "--ros-args", "-r", "a:=b", "--", "-h", "--ros-args", "-p", "c:=d"]) == ["x", "-h"]


def test_the_users_p_overrides_the_default_params_file():
    """rcl applies --params-file and -p in order: the default file comes first, so the user's value wins."""
    args = with_default_params(["localizer", "--ros-args", "-p", "threads:=3"])
    assert args[:4] == ["localizer", "--ros-args", "--params-file", str(default_params_file())]
    assert args[4:] == ["--ros-args", "-p", "threads:=3"]
    code = ("import sys, rclpy\nfrom gabl_ros.localizer import with_default_params\n"
            "rclpy.init(args=with_default_params(['localizer', '--ros-args', '-p', 'threads:=3']))\n"
            "n = rclpy.create_node('localizer')\n"
            "print('threads', n.declare_parameter('threads', 2).value, 'frame_id', n.declare_parameter('frame_id', 'x').value)\n"
            "n.destroy_node(); rclpy.shutdown()\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=rf.REPO, env=rf.ros_env(), capture_output=True, text=True,
                       timeout=60)
    assert "threads 3 frame_id ct" in r.stdout, r.stdout + r.stderr   # -p over the file, the file over the code


def test_the_tf_child_frame_is_the_images_frame_unless_set():
    assert PARAMS["camera_frame_id"][0] == ""
    assert camera_frame("", "camera") == "camera"          # what `gabl simulate --bag` stamps its images with
    assert camera_frame("", "") == "bronchoscope"
    assert camera_frame("scope_optical", "camera") == "scope_optical"
