"""`colcon build` of the package into a temporary workspace, then the executable found the way
`ros2 run gabl_ros localizer` finds it (ament index -> PREFIX/lib/gabl_ros/localizer)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import ros_fixtures as rf

pytest.importorskip("colcon_core", reason="colcon is not installed: run `make setup`")
pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed: run `make setup`")


@pytest.fixture(scope="module")
def install(tmp_path_factory):
    ws = tmp_path_factory.mktemp("ws")
    r = subprocess.run([sys.executable, "-m", "colcon", "--log-base", str(ws / "log"), "build",
                        "--base-paths", str(rf.REPO), "--build-base", str(ws / "build"),
                        "--install-base", str(ws / "install")], cwd=ws, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return ws / "install"


def ros2_run_env(install: Path) -> dict[str, str]:
    """What sourcing install/setup.bash sets for this package."""
    env = rf.ros_env()
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(install / "gabl_ros"), env.get("AMENT_PREFIX_PATH", "")]).rstrip(os.pathsep)
    site = next((install / "gabl_ros" / "lib").glob("python*/site-packages"), None)
    if site is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def resolve(install: Path, exe: str) -> Path:
    """ros2 run's lookup: the package prefix from the ament index, then lib/<package>/<exe>."""
    code = ("from ament_index_python.packages import get_package_prefix; "
            "print(get_package_prefix('gabl_ros'))")
    prefix = subprocess.run([sys.executable, "-c", code], env=ros2_run_env(install), capture_output=True,
                            text=True, check=True, timeout=60).stdout.strip()
    assert Path(prefix) == install / "gabl_ros"
    path = Path(prefix) / "lib" / "gabl_ros" / exe
    assert path.is_file() and os.access(path, os.X_OK), f"{path} is not an executable"
    return path


def test_installed_files(install):
    share = install / "gabl_ros" / "share" / "gabl_ros"
    assert (share / "package.xml").is_file() and (share / "config" / "localizer.yaml").is_file()
    assert (share / "config" / "fastdds_large_images.xml").is_file()   # README: for HD cameras
    assert (share / "launch" / "localizer.launch.py").is_file()
    assert (install / "gabl_ros" / "share" / "ament_index" / "resource_index" / "packages" / "gabl_ros").is_file()
    for exe in ("localizer", "replay", "record", "gabl"):
        resolve(install, exe)


def test_ros2_run_localizer_without_prior_is_a_clear_error(install):
    r = subprocess.run([str(resolve(install, "localizer"))], env=ros2_run_env(install), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "the parameter 'prior' is required" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_ros2_run_localizer_help(install):
    """`ros2 run gabl_ros localizer --help`: the node's usage from the installed config, not rclpy's
    UnknownROSArgsError."""
    r = subprocess.run([str(resolve(install, "localizer")), "--help"], env=ros2_run_env(install), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("usage: localizer"), r.stdout + r.stderr
    assert "camera_frame_id = ''" in r.stdout and "Traceback" not in r.stderr, r.stdout + r.stderr


def test_ros2_run_localizer_starts_the_real_node(install, tmp_path):
    model, prior = rf.model_and_prior(tmp_path)
    proc = rf.NodeProcess(f"prior:={prior}", f"model:={model}", cmd=[str(resolve(install, "localizer"))],
                          env=ros2_run_env(install))
    try:
        assert proc.wait_for("localizing on", 60), proc.output
    finally:
        rc = proc.stop()
    assert rc == 0 and "Traceback" not in proc.output, proc.output
