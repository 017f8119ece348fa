"""`python -m training.ablate`: train, export and evaluate each variant (tiny preset, one step), with
arguments after `--` passed to every `gabl train` (here --init: the fine-tuning ablation)."""
import json

import pytest

from gabl_core.cli import main as gabl
from gabl_core.errors import GablError
from model_data import make_dataset
from training.ablate import main


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("abl")
    return make_dataset(root / "train", cases=2), make_dataset(root / "eval", cases=1, num_frames=16)


def test_ablate_table_over_two_sets_from_one_init(sets, tmp_path, capsys):
    train, ev = sets
    init = tmp_path / "init"
    assert gabl(["train", "--preset", "tiny", "--data", str(train), "--out", str(init), "--clip-len", "8",
                 "--steps", "1", "--no-progress"]) == 0
    capsys.readouterr()
    out = tmp_path / "abl"
    args = ["--data", str(train), "--eval", str(ev), "--eval", str(train), "--out", str(out), "--steps", "1",
            "--preset", "tiny", "--only", "full,w/o tracker", "--json"]
    train_args = ["--init", str(init / "checkpoint.pt"), "--clip-len", "8"]
    assert main(args + ["--", *train_args]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [(r["variant"], r["eval"]) for r in result["rows"]] == [
        ("full", str(ev)), ("w/o tracker", str(ev)), ("full", str(train)), ("w/o tracker", str(train))]
    assert all(r["ATE_trans"] >= 0 and 0 <= r["SR-10"] <= 100 for r in result["rows"])
    assert result["train_args"][:2] == ["--init", str(init / "checkpoint.pt")]
    table = (out / "ablations.md").read_text()
    assert "w/o tracker" in table and "--init" in table
    conf = {v: json.loads((out / v / "config.json").read_text())["model"] for v in ("full", "w_o_tracker")}
    assert conf["full"]["use_tracker"] is True and conf["w_o_tracker"]["use_tracker"] is False
    assert (out / "w_o_tracker_onnx" / "frame_step.onnx").is_file()
    # the evaluations are kept: the same call makes the table from them without training or evaluating
    kept = json.loads(next(out.glob("full_eval_*eval.json")).read_text())
    assert any(r["case"] == "mean" and r["estimate"] == "carina" for r in kept["rows"])
    mtimes = {f: f.stat().st_mtime_ns for f in out.glob("*.json")}
    assert len(mtimes) == 4
    capsys.readouterr()
    assert main(args + ["--", *train_args]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"] == result["rows"]
    assert {f: f.stat().st_mtime_ns for f in out.glob("*.json")} == mtimes
    # --reevaluate evaluates again (same export, same figures)
    assert main(args + ["--reevaluate", "--", *train_args]) == 0
    assert all(f.stat().st_mtime_ns != t for f, t in mtimes.items())
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"] == result["rows"]
    # a run made with other settings is not reused as if it were this one
    with pytest.raises(GablError, match="trained with other settings") as e:
        main(args + ["--", "--clip-len", "8"])
    assert "--retrain" in e.value.fix


def test_ablate_refuses_bad_arguments_with_the_fix(sets, tmp_path):
    train, ev = sets
    base = ["--data", str(train), "--eval", str(ev), "--out", str(tmp_path / "abl"), "--preset", "tiny"]
    with pytest.raises(GablError, match="unknown variant"):
        main(base + ["--only", "w/o everything"])
    for own in (["--no-tracker"], ["--no-track"], ["--steps", "5"], ["--out", "x"]):
        with pytest.raises(GablError, match="would override what this command sets"):
            main(base + ["--", *own])
    with pytest.raises(SystemExit):
        main(base + ["--", "--no-such-option"])
    with pytest.raises(GablError, match="is not a folder"):
        main(base + ["--eval", str(tmp_path / "missing")])
    assert not (tmp_path / "abl").exists()


def test_only_selects_a_variant_whose_name_holds_a_comma():
    """--only: a name with its own comma, or the short keys; the tables keep the names."""
    from training.ablate import VARIANTS, parse_only
    assert parse_only("w/o GCN (linear, no tree)") == ["w/o GCN (linear, no tree)"]
    assert parse_only("full, w/o GCN (linear, no tree),w/o tracker") == ["full", "w/o GCN (linear, no tree)", "w/o tracker"]
    assert parse_only("no-gcn,no-matcher,full") == ["w/o GCN (linear, no tree)", "w/o matcher", "full"]
    assert all(n in VARIANTS for n in parse_only("no-gcn,no-regressor,no-tracker,no-matcher"))
    with pytest.raises(GablError, match="unknown variant 'w/o GCN' in --only"):
        parse_only("w/o GCN, full")
