"""`gabl diagnose`: it tells a model that uses the frames from one whose output ignores them."""
import json

import torch

from gabl_core.cli import main
from gabl_core.model.gabl import GABL
from gabl_core.model.presets import get_preset
from model_data import make_dataset
from training.data import Case, ClipConf, find_cases
from training.diagnose import diagnose


def _cases(tmp_path, n=2):
    conf, clip = get_preset("tiny"), ClipConf(clip_len=8)
    return [Case(p, conf, clip) for p in find_cases(make_dataset(tmp_path / "d", cases=n))], conf, clip


def test_a_collapsed_model_reads_zero_and_a_live_one_does_not(tmp_path):
    cases, conf, clip = _cases(tmp_path)
    torch.manual_seed(0)
    live = GABL(conf)
    with torch.no_grad():    # random weights that let the frames through strongly
        live.rgb_encoder.fc.weight.mul_(30.0)
        live.graph_encoder.layers[-1].weight.mul_(300.0)   # anchor embeddings large enough for sharp logits
        live.tracker.mlp[-1].weight.normal_()               # the head starts at zero (heads.PoseHead)
    res = diagnose(live, cases, conf, clip, batches=2)
    assert res["z_video_variation"] > 0.05 and res["residual_frame_norm"] > 0.05 * res["residual_constant_norm"]
    assert abs(res["image_gain_nats"]) > 1e-3 and abs(res["track_image_gain"]) > 1e-4
    assert abs(res["frame_image_gain_nats"]) > 1e-3
    assert res["layer0_mlp_frame_norm"] > 1e-3 and res["layer0_attn_frame_norm"] > 1e-3
    # The RGB encoder's output zeroed: every frame gives the same z_video, so the frames are worth nothing.
    with torch.no_grad():
        live.rgb_encoder.fc.weight.zero_()
        live.rgb_encoder.fc.bias.zero_()
    res = diagnose(live, cases, conf, clip, batches=2)
    assert res["z_video_variation"] < 1e-5 and res["residual_frame_norm"] < 1e-4 * res["residual_constant_norm"]
    assert abs(res["image_gain_nats"]) < 1e-5 and abs(res["track_image_gain"]) < 1e-6
    assert abs(res["frame_image_gain_nats"]) < 1e-6 and res["frame_anchor_error_mm"] >= 0
    # ... and no block adds anything that varies with the frame
    assert all(res[f"layer{i}_{part}_frame_norm"] < 1e-4 * max(1.0, res[f"layer{i}_{part}_constant_norm"])
               for i in range(conf.transformer.num_layers) for part in ("attn", "mlp"))
    assert res["anchor_error_mm"] >= 0


def test_cli_table_json_and_errors(tmp_path, capsys):
    data = make_dataset(tmp_path / "data", cases=2)
    run = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--data", str(data), "--out", str(run), "--clip-len", "8",
                 "--steps", "2", "--log-every", "1", "--no-progress"]) == 0
    capsys.readouterr()
    args = ["diagnose", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data), "--batches", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "(step 2) on 2 cases" in out and "image_gain_nats" in out and "z_video_variation" in out
    assert "layer0_attn_constant_norm" not in out
    assert main(args + ["--layers"]) == 0
    out = capsys.readouterr().out
    assert "layer0_attn_constant_norm" in out and "layer1_mlp_frame_norm" in out
    assert main(args + ["--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["step"] == 2 and res["cases"] == 2 and "track_image_gain" in res
    assert res["layer0_mlp_constant_norm"] > 0 and res["layer0_mlp_frame_norm"] >= 0
    assert res["pose_keep_prob"] == 0.0 and res["batch_stats"] is False
    assert main(args + ["--batch-stats", "--pose-keep-prob", "0.25"]) == 0
    assert "BatchNorm on batch statistics, pose tokens kept with p = 0.25" in capsys.readouterr().out
    assert main(args + ["--pose-keep-prob", "2"]) == 2
    assert "--pose-keep-prob must be in [0, 1]" in capsys.readouterr().err
    assert main(["diagnose", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data / "case_0000")]) == 2
    assert "at least 2 cases" in capsys.readouterr().err
    assert main(["diagnose", "--checkpoint", str(tmp_path / "none.pt"), "--data", str(data)]) == 2
    assert "does not exist" in capsys.readouterr().err
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    state["model"].pop(next(iter(state["model"])))       # weights that do not fit the configuration
    torch.save(state, tmp_path / "broken.pt")
    for cmd in (["diagnose", "--checkpoint", str(tmp_path / "broken.pt"), "--data", str(data)],
                ["export", str(tmp_path / "broken.pt"), "--out", str(tmp_path / "model")]):
        assert main(cmd) == 2
        assert "do not fit its configuration" in capsys.readouterr().err
    assert not (tmp_path / "model").exists()
    assert main(args + ["--threads", "0"]) == 2
    assert main(args + ["--clip-len", "1"]) == 2
    assert "--clip-len >= 2" in capsys.readouterr().err


def test_training_conditions_pose_tokens_and_batch_statistics(tmp_path):
    """--pose-keep-prob feeds the ground-truth pose tokens (a model blind to its frames then varies with the
    poses); --batch-stats normalises by the batch (another function than the running statistics)."""
    cases, conf, clip = _cases(tmp_path)
    torch.manual_seed(0)
    model = GABL(conf)
    with torch.no_grad():    # blind to the frames
        model.rgb_encoder.fc.weight.zero_()
        model.rgb_encoder.fc.bias.zero_()
    blind = diagnose(model, cases, conf, clip, batches=2)
    posed = diagnose(model, cases, conf, clip, batches=2, pose_keep_prob=1.0)
    assert blind["z_video_variation"] < 1e-5 < 0.01 < posed["z_video_variation"]
    assert diagnose(model, cases, conf, clip, batches=2) == blind   # the default draws the same batches
    live = GABL(conf)
    eval_mode = diagnose(live, cases, conf, clip, batches=2)
    train_stats = diagnose(live, cases, conf, clip, batches=2, batch_stats=True)
    assert abs(eval_mode["frame_coarse_ce"] - train_stats["frame_coarse_ce"]) > 1e-4


def test_offset_errors_against_no_offset(tmp_path):
    """An untrained head outputs no offset (heads.PoseHead starts at zero): its errors equal the
    no-offset reference exactly; a head pushed off zero errs more than that reference."""
    cases, conf, clip = _cases(tmp_path)
    torch.manual_seed(0)
    m = GABL(conf)
    res = diagnose(m, cases, conf, clip, batches=2)
    for head in ("fine", "track"):
        assert res[f"{head}_trans_rmse_mm"] == res[f"{head}_trans_rmse_mm_zero"] > 0
    assert res["fine_rot_rmse"] == res["fine_rot_rmse_zero"]
    with torch.no_grad():
        m.regressor.mlp[-1].bias[:3] = 5.0                # 5 units (50 mm) on each axis: 87 mm off, whatever the frame
    res = diagnose(m, cases, conf, clip, batches=2)
    assert res["fine_trans_rmse_mm"] > 40 > res["fine_trans_rmse_mm_zero"]
