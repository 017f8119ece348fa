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


def test_checks_name_a_file_in_the_way_and_make_nothing(tmp_path):
    from gabl_core.fileio import check_folder_writable, check_writable
    (tmp_path / "afile").write_text("x")
    with pytest.raises(GablError, match="afile is a file, not a folder"):
        check_writable(tmp_path / "afile" / "sub" / "x.pt")
    with pytest.raises(GablError, match="--out .*afile is a file"):
        check_folder_writable(tmp_path / "afile")
    with pytest.raises(GablError, match="afile is a file, not a folder"):
        check_folder_writable(tmp_path / "afile" / "run")
    check_folder_writable(tmp_path / "new" / "run")          # writable, and nothing is made
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]
