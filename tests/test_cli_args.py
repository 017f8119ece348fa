"""Command-line arguments: every --seed is an integer >= 0, refused by the argument parser (numpy's
generators raise a bare ValueError for a negative seed, after the work has started); `gabl --help`."""
from __future__ import annotations

import pytest

from gabl_core.cli import main as gabl


@pytest.mark.parametrize("argv", [
    ["airway", "generate", "--seed", "-5", "--out", "OUT"],
    ["prior", "build", "AIRWAY", "--out", "OUT.npz", "--seed", "-1"],
    ["simulate", "--cases", "1", "--frames", "8", "--size", "64", "--out", "OUT", "--seed", "-1"],
])
def test_a_negative_seed_is_refused_at_parsing(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        gabl(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "argument --seed:" in err and "is negative: seeds are integers >= 0" in err, err
    assert list(tmp_path.iterdir()) == [], "nothing is written"


def test_a_seed_that_is_no_integer_is_named():
    from gabl_core.airway.io import seed_arg
    with pytest.raises(Exception, match="'x' is not an integer"):
        seed_arg("x")
    assert seed_arg("0") == 0 and seed_arg("12") == 12


def test_gabl_help_names_every_benchmark(capsys):
    from gabl_core.bench import BENCHES
    assert gabl(["--help"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("bench "))
    assert all(name in line for name in BENCHES), line
