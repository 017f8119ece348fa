"""package.xml: a valid format 3 manifest whose exec_depends name what the package imports at run time,
so that `rosdep install --from-paths` gives a colcon user a node that starts."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _package():
    catkin_pkg = pytest.importorskip("catkin_pkg.package", reason="catkin_pkg is not installed")
    pkg = catkin_pkg.parse_package(REPO / "package.xml")
    pkg.validate()
    return pkg


def test_package_xml_is_valid_format_3():
    pkg = _package()
    assert pkg.package_format == 3 and pkg.name == "gabl_ros"
    assert [e.content for e in pkg.exports if e.tagname == "build_type"] == ["ament_python"]


def test_exec_depends_cover_the_run_time_imports():
    deps = {d.name for d in _package().exec_depends}
    # ROS packages imported by the node, replay, record and the launch file
    ros = set()
    for f in [*REPO.glob("gabl_ros/*.py"), *REPO.glob("bags/*.py"), *REPO.glob("launch/*.py")]:
        ros |= set(re.findall(r"^\s*(?:from|import) (\w+_msgs|\w+_srvs|rcl_interfaces|builtin_interfaces|rclpy|"
                              r"launch_ros|launch|ament_index_python)\b", f.read_text(), re.M))
    assert ros and ros <= deps, sorted(ros - deps)
    assert {"tf2_ros_py", "python3-numpy", "python3-scipy", "python3-networkx", "python3-opencv"} <= deps
