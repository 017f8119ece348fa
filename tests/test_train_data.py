"""training.data: a damaged case is one clear error naming the case and the file, in train, diagnose and
evaluate alike (one reading of the files, training.data.read_frames)."""
import json

import numpy as np
import pytest

from gabl_core.cli import main
from gabl_core.errors import GablError
from gabl_core.model.presets import get_preset
from model_data import make_dataset
from training.data import Case, ClipConf


def damage(case, how):
    if how == "truncated rgb":
        data = (case / "rgb.npy").read_bytes()
        (case / "rgb.npy").write_bytes(data[:len(data) // 2])
    elif how == "invalid meta":
        (case / "meta.json").write_text("{not json")
    elif how == "poses shape":
        np.save(case / "poses.npy", np.zeros((5, 3, 4)))
    elif how == "rgb shape":
        np.save(case / "rgb.npy", np.zeros((40, 48, 48), np.uint8))
    elif how == "nan pose":
        poses = np.load(case / "poses.npy")
        poses[7, 0, 3] = np.nan
        poses[9] = np.inf
        np.save(case / "poses.npy", poses)


CASES = {"truncated rgb": "unreadable array rgb.npy", "invalid meta": "unreadable meta.json",
         "poses shape": "expected [N, H, W, 3] uint8 and [N, 4, 4]", "rgb shape": "expected [N, H, W, 3] uint8",
         "nan pose": "non-finite ground-truth pose (NaN or inf) at frame 7 (and 1 more frames)"}


@pytest.mark.parametrize("how", list(CASES))
def test_a_damaged_case_is_named(tmp_path, how):
    case = make_dataset(tmp_path / "d", cases=1)/ "case_0000"
    damage(case, how)
    with pytest.raises(GablError, match="regenerate it with `gabl simulate`") as e:
        Case(case, get_preset("tiny"), ClipConf(clip_len=8))
    assert str(case) in str(e.value) and CASES[how] in str(e.value)


def test_train_and_diagnose_give_the_same_error(tmp_path, capsys):
    data = make_dataset(tmp_path / "d", cases=2)
    damage(data / "case_0001", "nan pose")
    args = ["--preset", "tiny", "--data", str(data), "--clip-len", "8", "--steps", "1", "--no-progress"]
    assert main(["train", *args, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "case_0001: poses.npy holds a non-finite ground-truth pose" in err and "diverged" not in err
    assert not (tmp_path / "run").exists()
    # diagnose reads the cases the same way (a checkpoint of the other, whole case first)
    good = make_dataset(tmp_path / "g", cases=1)
    assert main(["train", *args[:3], str(good), *args[4:], "--out", str(tmp_path / "ok")]) == 0
    capsys.readouterr()
    assert main(["diagnose", "--checkpoint", str(tmp_path / "ok" / "checkpoint.pt"), "--data", str(data)]) == 2
    assert "case_0001: poses.npy holds a non-finite ground-truth pose" in capsys.readouterr().err


def test_strict_json_writes_null_for_nan(capsys):
    from gabl_core.report import dumps, emit
    text = dumps({"a": float("nan"), "b": [np.float32(1.5), np.float64("inf")], "c": np.arange(2)})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}")) == {
        "a": None, "b": [1.5, None], "c": [0, 1]}
    emit({"rows": [{"fps": float("nan")}]}, "table", True)
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["rows"] == [{"fps": None}]
