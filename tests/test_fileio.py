"""gabl_core.fileio.atomic_path: what is written appears whole or not at all, and what was there stays until then."""
import pytest

from gabl_core.errors import GablError
from gabl_core.fileio import atomic_path


def test_a_file_appears_whole_or_not_at_all(tmp_path):
    out = tmp_path / "a.txt"
    with atomic_path(out) as tmp:
        tmp.write_text("one")
    assert out.read_text() == "one"
    with pytest.raises(RuntimeError):
        with atomic_path(out) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed mid-write")
    assert out.read_text() == "one" and sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    with pytest.raises(GablError, match="exists"):
        with atomic_path(out, overwrite=False):
            pass


def test_a_folder_replaces_a_folder_and_never_a_file_a_folder(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "old").write_text("old")
    with atomic_path(out) as tmp:
        tmp.mkdir()
        (tmp / "new").write_text("new")
    assert [p.name for p in out.iterdir()] == ["new"] and [p.name for p in tmp_path.iterdir()] == ["d"]
    with pytest.raises(GablError, match="is a folder, and what was written is not"):
        with atomic_path(out) as tmp:
            tmp.write_text("a file")
    assert (out / "new").read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["d"]
