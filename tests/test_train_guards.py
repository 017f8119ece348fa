"""`gabl train` guards: a run is continued or replaced only when asked, resume continues exactly that run,
a non-finite step never reaches the weights, and bad options or checkpoints are clear errors up front."""
import csv
import json

import pytest
import torch

import training.train as tt
from gabl_core.cli import main
from gabl_core.errors import GablError
from model_data import make_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ds") / "data", cases=2)


def base(data, out, *extra):
    return ["train", "--preset", "tiny", "--data", str(data), "--out", str(out), "--clip-len", "8",
            "--no-progress", "--threads", "1", *extra]


def steps(run):
    with open(run / "log.csv") as f:
        return [r["step"] for r in csv.DictReader(f)]


def test_a_run_is_replaced_only_with_overwrite(data, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(base(data, run, "--steps", "2", "--log-every", "1")) == 0
    before = (run / "checkpoint.pt").read_bytes()
    assert main(base(data, run, "--steps", "1")) == 2
    err = capsys.readouterr().err
    assert "holds a run" in err and "--resume" in err and "--overwrite" in err
    assert (run / "checkpoint.pt").read_bytes() == before and steps(run) == ["1", "2"]
    (run / "notes.txt").write_text("mine")
    assert main(base(data, run, "--steps", "1", "--overwrite")) == 0
    assert steps(run) == ["1"] and torch.load(run / "checkpoint.pt", weights_only=False)["step"] == 1
    assert (run / "notes.txt").read_text() == "mine"
    assert main(base(data, run, "--steps", "2", "--overwrite", "--resume")) == 2


def test_resume_continues_exactly_the_run(data, tmp_path, capsys):
    run = tmp_path / "run"
    args = base(data, run, "--log-every", "1", "--checkpoint-every", "2", "--seed", "3")
    assert main(args + ["--steps", "2"]) == 0
    at2 = (run / "checkpoint.pt").read_bytes()
    assert main(args + ["--steps", "4", "--resume"]) == 0
    # killed after step 3's row, before its checkpoint: the rows past the checkpoint are logged once
    (run / "checkpoint.pt").write_bytes(at2)
    assert main(args + ["--steps", "4", "--resume"]) == 0
    assert steps(run) == ["1", "2", "3", "4"]
    config = (run / "config.json").read_text()
    capsys.readouterr()
    assert main(args + ["--steps", "3", "--resume"]) == 2
    assert "at step 4, past --steps 3" in capsys.readouterr().err
    assert main(args + ["--steps", "4", "--resume"]) == 0             # already there: nothing to do
    assert "nothing to train" in capsys.readouterr().out
    for other, named in ((["--seed", "4"], "--seed: 3 there, 4 here"), (["--clip-len", "6"], "--clip-len: 8 there, 6 here"),
                         (["--batch", "1"], "--batch: 2 there, 1 here")):
        assert main(base(data, run, "--log-every", "1", "--checkpoint-every", "2", "--seed", "3", "--steps", "6",
                         "--resume", *other)) == 2
        assert named in capsys.readouterr().err
    assert (run / "config.json").read_text() == config and steps(run) == ["1", "2", "3", "4"]
    # the lr may change (the remedy for a divergence), with a note
    assert main(args + ["--steps", "5", "--resume", "--lr", "5e-4"]) == 0
    assert "lr 0.001 -> 0.0005 from step 4" in capsys.readouterr().err
    assert json.loads((run / "config.json").read_text())["train"]["lr"] == 5e-4


def _nan_gradients_from(call: int, monkeypatch):
    """From the call-th training step on, the loss stays finite but its gradients are NaN
    (d sqrt(x)/dx at 0 is inf, times 0)."""
    real = tt.train_step_module
    calls = []

    def patched(model, precision="fp32"):
        module = real(model, precision)
        forward = module.forward

        def poisoned(*a, **k):
            losses = forward(*a, **k)
            calls.append(1)
            if len(calls) >= call:
                losses["total"] = losses["total"] + torch.sqrt(0 * sum(p.sum() for p in model.parameters()))
            return losses
        module.forward = poisoned
        return module
    monkeypatch.setattr(tt, "train_step_module", patched)


def test_nonfinite_gradients_stop_before_they_reach_the_weights(data, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    _nan_gradients_from(3, monkeypatch)
    assert main(base(data, run, "--steps", "4", "--checkpoint-every", "2", "--log-every", "1")) == 2
    err = capsys.readouterr().err
    assert "diverged at step 2" in err and "gradient norm nan" in err
    assert f"the last checkpoint is {run / 'checkpoint.pt'} (step 2)" in err and "--resume" in err
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["step"] == 2 and all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())
    _nan_gradients_from(1, monkeypatch)
    assert main(base(data, tmp_path / "new", "--steps", "2")) == 2
    assert "no checkpoint was saved yet" in capsys.readouterr().err
    assert not (tmp_path / "new" / "checkpoint.pt").exists()


def test_nonfinite_weights_are_never_saved(tmp_path):
    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import get_preset
    from training.data import ClipConf
    model = GABL(get_preset("tiny"))
    optim = torch.optim.AdamW(model.parameters())
    with torch.no_grad():
        model.null_pose.fill_(float("nan"))
    with pytest.raises(GablError, match="not finite .*null_pose"):
        tt.save_checkpoint(tmp_path / "c.pt", model, optim, 3, model.conf, tt.TrainConf(), ClipConf())
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("bad, message", [
    (["--checkpoint-every", "0"], "--checkpoint-every must be at least 1"),
    (["--log-every", "0"], "--log-every must be at least 1"),
    (["--lr", "-1"], "--lr must be a finite number >= 0"), (["--lr", "nan"], "--lr must be a finite number"),
    (["--threads", "-3"], "--threads must be >= 0"), (["--warmup", "-1"], "--warmup must be >= 0"),
    (["--frame-coarse-weight", "inf"], "--frame-coarse-weight must be >= 0 and finite"),
    (["--label-view-mm", "inf"], "--label-view-mm must be >= 0")])
def test_bad_options_are_refused_before_anything_is_written(data, tmp_path, capsys, bad, message):
    assert main(base(data, tmp_path / "run", "--steps", "1", *bad)) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_bad_out_is_refused_before_the_cases_load(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    for out, message in (("afile", "is a file"), ("afile/sub", "afile is a file, not a folder")):
        # the dataset does not exist either: the --out error comes first
        assert main(base(tmp_path / "nowhere", tmp_path / out, "--steps", "1")) == 2
        assert message in capsys.readouterr().err
    assert (tmp_path / "afile").read_text() == "x"


def test_freeze_bn_resume_needs_a_checkpoint(data, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(base(data, tmp_path / "empty", "--steps", "1", "--resume", "--freeze-bn")) == 2
    assert "pass --init a trained checkpoint" in capsys.readouterr().err
    assert not list((tmp_path / "empty").iterdir())


def test_checkpoints_that_are_not_ones_are_clear_errors(data, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(base(data, run, "--steps", "1")) == 0
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    torch.save({"weights": state["model"]}, tmp_path / "other.pt")            # a torch file, not a checkpoint
    for cmd in (["export", str(tmp_path / "other.pt"), "--out", str(tmp_path / "m")],
                base(data, tmp_path / "b", "--steps", "1", "--init", str(tmp_path / "other.pt"))):
        assert main(cmd) == 2
        assert "not a checkpoint of `gabl train` or `gabl import` (it lacks model, model_conf, step)" in capsys.readouterr().err
    (tmp_path / "c").mkdir()
    (tmp_path / "other.pt").rename(tmp_path / "c" / "checkpoint.pt")
    assert main(base(data, tmp_path / "c", "--steps", "2", "--resume")) == 2
    err = capsys.readouterr().err
    assert "it lacks model" in err and "written by `gabl import`" not in err
    # a weight missing: named, not a RuntimeError
    del state["model"]["null_pose"]
    torch.save(state, run / "checkpoint.pt")
    assert main(base(data, run, "--steps", "2", "--resume")) == 2
    assert "do not fit its configuration" in capsys.readouterr().err
    # the fixes name what each command takes
    assert main(base(data, tmp_path / "d", "--steps", "1", "--init", str(tmp_path / "nope.pt"))) == 2
    assert "--untrained" not in capsys.readouterr().err
    model = tmp_path / "model"
    model.mkdir()
    (model / "frame_step.onnx").write_bytes(b"")
    for cmd in (base(data, tmp_path / "d", "--steps", "1", "--init", str(model)),
                ["diagnose", "--checkpoint", str(model), "--data", str(data)]):
        assert main(cmd) == 2
        err = capsys.readouterr().err
        assert "is an exported model folder" in err and f"gabl import {model}" in err and "--untrained" not in err


def test_trim_log_drops_a_row_cut_off_mid_write(tmp_path):
    """A last row cut off after its first characters ('4' of '40,...') is not kept as step 4."""
    from training.train import LOG_FIELDS, trim_log
    log = tmp_path / "log.csv"
    rows = [",".join([str(s)] + ["1.0"] * (len(LOG_FIELDS) - 1)) for s in (10, 20, 30)]
    log.write_text(",".join(LOG_FIELDS) + "\n" + "\n".join(rows) + "\n4")
    trim_log(log, 20)
    assert [line.split(",")[0] for line in log.read_text().splitlines()[1:]] == ["10", "20"]
