"""`gabl demo` and `gabl bench ros` hand the node, replay and record absolute paths: their children run in
the repository root (gabl_ros.procs.Child), where a relative path given by the user names another file."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from gabl_core.errors import GablError

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed: run `make setup`")


class FakeChild:
    """Records its arguments; 'fails to start', so that nothing runs."""
    started: list[list[str]] = []

    def __init__(self, name, args, env, echo=False, executable=None):
        FakeChild.started.append(list(args))
        self.output = ""

    def wait_for(self, text, timeout):
        raise GablError("fake child: not started")

    def stop(self, timeout=10.0):
        return 0


@pytest.fixture
def rel(tmp_path, monkeypatch):
    """cwd = a folder holding a prior and a bag folder, given by relative paths."""
    from gabl_ros import procs
    from gabl_ros.demo import DEMO
    shutil.copy(DEMO / "prior.npz", tmp_path / "rel.npz")
    (tmp_path / "bag").mkdir()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(procs, "Child", FakeChild)
    FakeChild.started = []
    return tmp_path


@pytest.mark.parametrize("module, args", [("gabl_ros.demo", ["--bag", "bag", "--keep", "out"]),
                                          ("gabl_ros.bench", ["--only", "0", "--seconds", "1"])])
def test_children_get_absolute_paths(rel, module, args):
    """The node runs in the repository root (procs.Child): a relative --prior must reach it absolute."""
    import importlib
    main = importlib.import_module(module).main
    with pytest.raises(GablError, match="fake child"):
        main(["--prior", "rel.npz", *args])
    (node_args,) = FakeChild.started
    assert f"prior:={rel / 'rel.npz'}" in node_args, node_args
    assert all(Path(a.split(":=", 1)[1]).is_absolute() for a in node_args if a.startswith(("prior:=", "model:=")))


def test_demo_refuses_a_missing_bag_by_its_absolute_path(rel):
    from gabl_ros.demo import main
    with pytest.raises(GablError, match=f"bag {rel / 'nope'} does not exist"):
        main(["--prior", "rel.npz", "--bag", "nope"])


def test_demo_bag_hint_names_simulate_demo(tmp_path):
    from gabl_ros.demo import find_demo_bag
    with pytest.raises(GablError, match=r"`gabl simulate --demo` writes bags/demo/"):
        find_demo_bag(tmp_path)
