"""`gabl import`: exported ONNX graphs back to torch weights that compute what the graphs compute, and
train on with `gabl train --init ... --freeze-bn`."""
from pathlib import Path

import numpy as np
import pytest
import torch

from gabl_core.cli import main
from gabl_core.errors import GablError
from gabl_core.model.gabl import GABL
from gabl_core.model.presets import get_preset
from model_data import make_dataset
from training.export import export_model
from training.import_onnx import check_against_onnx, import_model

pytest.importorskip("onnxruntime")
SHIPPED = Path(__file__).resolve().parents[1] / "gabl_core" / "models" / "realtime"


def trained_like(conf) -> GABL:
    """A model whose BatchNorms hold non-trivial running statistics and affine weights (as a trained one
    does), so that folding them into the convolutions is really exercised."""
    torch.manual_seed(1)
    model = GABL(conf)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    return model.eval()


@pytest.mark.parametrize("overrides", [{}, {"skip_rgb": True}, {"use_regressor": False, "use_gcn": False}],
                         ids=["paper_heads", "skip_rgb", "ablated"])
def test_export_then_import_gives_the_same_function(tmp_path, overrides):
    model = trained_like(get_preset("tiny", **overrides))
    # float32 weights, to compare with the original (float16 ones agree with their own graphs: below)
    out = export_model(model, tmp_path / "m", anchor_weights="float32")
    imported, info = import_model(out, seed=5)
    assert info["max_abs_diff"] < 1e-4
    assert import_model(export_model(model, tmp_path / "m16"), seed=5)[1]["max_abs_diff"] < 1e-4
    assert {k.split(".")[0] for k in info["fresh"]} == {"matcher"}   # the training-only head
    # the batched training-mode forward (eval BatchNorm, as --freeze-bn trains) agrees with the original's
    rgb = torch.rand(1, 10, 3, model.conf.input_size, model.conf.input_size)
    K = 6
    adj = torch.diag(torch.ones(K - 1), 1)
    adj = adj + adj.T
    emb_args = (torch.rand(K, 1, model.conf.depth_size, model.conf.depth_size) * 30, torch.randn(K, 9), adj)
    with torch.no_grad():
        a, b = (m.eval()(rgb, m.encode_anchors(*emb_args)[None]) for m in (model, imported))
    for k in ("anchor_logits", "z_video", "fine_pose", "track_pose"):
        if k in a:
            torch.testing.assert_close(b[k], a[k], atol=2e-5, rtol=1e-4)
    # a corrupted import is caught by the check against onnxruntime
    imported.transformer.layers[0].mlp.up.weight.data += 0.05
    assert check_against_onnx(imported, out) > 1e-3


def test_norm_scale_init_puts_the_scale_back_into_the_batchnorm(tmp_path):
    """--norm-scale init: the same function, each folded convolution at its initialisation's size."""
    model = trained_like(get_preset("tiny"))
    out = export_model(model, tmp_path / "m")
    (plain, _), (scaled, info) = (import_model(out, seed=5, norm_scale=n) for n in ("identity", "init"))
    assert info["max_abs_diff"] < 1e-4 and info["norm_scale"] == "init"
    torch.manual_seed(5)
    fresh = GABL(model.conf).state_dict()
    a, b = plain.state_dict(), scaled.state_dict()
    conv = "depth_encoder.stem.0.weight"          # folded with the BatchNorm stem.1
    rms = b[conv].flatten(1).pow(2).mean(1).sqrt()
    torch.testing.assert_close(rms, torch.full_like(rms, fresh[conv].pow(2).mean().sqrt().item()))
    assert not torch.allclose(b["depth_encoder.stem.1.weight"], torch.ones(1))
    torch.testing.assert_close(b[conv] * b["depth_encoder.stem.1.weight"][:, None, None, None], a[conv])


def test_the_shipped_model_imports_and_trains(tmp_path, capsys):
    """The shipped graphs -> a checkpoint whose re-export computes the shipped outputs; --init takes it."""
    ckpt = tmp_path / "shipped.pt"
    assert main(["import", str(SHIPPED), "--out", str(ckpt)]) == 0
    assert "torch and onnxruntime agree" in capsys.readouterr().out
    state = torch.load(ckpt, weights_only=False)
    model = GABL(get_preset("realtime"))
    model = GABL(type(model.conf).from_dict(state["model_conf"]))
    model.load_state_dict(state["model"])
    assert check_against_onnx(model, SHIPPED, frames=3) < 1e-4
    # a few steps of fine-tuning from it, as the model card's recipe does
    data = make_dataset(tmp_path / "data", cases=2, size=128, depth_size=64, num_anchors=8)
    args = ["train", "--preset", "realtime", "--skip-rgb", "--pose-keep-prob", "0", "--freeze-bn", "--data", str(data),
            "--out", str(tmp_path / "run"), "--init", str(ckpt), "--steps", "1", "--clip-len", "4",
            "--no-progress", "--log-every", "1"]
    assert main(args) == 0, capsys.readouterr().err
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["step"] == 1
    # `gabl diagnose` reads it too (it holds no clip_conf), and resuming it is a clear error, not a traceback
    assert main(["diagnose", "--checkpoint", str(ckpt), "--data", str(data), "--batches", "1", "--clip-len", "8"]) == 0
    assert f"{ckpt} (step 0) on 2 cases" in capsys.readouterr().out
    resumed = tmp_path / "resumed"
    resumed.mkdir()
    (resumed / "checkpoint.pt").write_bytes(ckpt.read_bytes())
    assert main(args[:args.index("--out") + 1] + [str(resumed), "--resume", "--steps", "2", "--clip-len", "4",
                                                "--no-progress"]) == 2
    assert "train from it with --init" in capsys.readouterr().err


def test_a_folder_without_graphs_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(GablError, match="holds no anchor_encoder.onnx"):
        import_model(tmp_path)
    assert main(["import", str(tmp_path), "--out", str(tmp_path / "x.pt")]) == 2
    assert "gabl export" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()
    # a damaged graph file: named, not a traceback
    for f in ("anchor_encoder.onnx", "frame_step.onnx"):
        (tmp_path / f).write_bytes(b"not a graph")
    with pytest.raises(GablError, match="anchor_encoder.onnx is not a readable ONNX graph"):
        import_model(tmp_path)


def test_import_out_is_checked_before_the_import(tmp_path, capsys):
    """An existing --out checkpoint is kept unless --overwrite; a folder or a path under a file is refused
    (before the graphs are read: here there are none, and the --out error comes first)."""
    (tmp_path / "old.pt").write_bytes(b"old")
    (tmp_path / "afile").write_text("x")
    for out, msg in (("old.pt", "exists. Fix: pass --overwrite"), (".", "is a folder"),
                     ("afile/x.pt", "afile is a file, not a folder")):
        assert main(["import", str(tmp_path / "nowhere"), "--out", str(tmp_path / out)]) == 2
        assert msg in capsys.readouterr().err
    assert (tmp_path / "old.pt").read_bytes() == b"old"
    # with --overwrite the --out check passes and the missing graphs are the error
    assert main(["import", str(tmp_path / "nowhere"), "--out", str(tmp_path / "old.pt"), "--overwrite"]) == 2
    assert "holds no anchor_encoder.onnx" in capsys.readouterr().err
    assert (tmp_path / "old.pt").read_bytes() == b"old"
