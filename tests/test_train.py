"""`gabl train`: a few steps on a synthetic dataset, resume, 2-process DDP (gloo), the paper preset."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gabl_core.cli import main
from model_data import make_dataset

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ds") / "data", cases=2)


def rows(run):
    with open(run / "log.csv") as f:
        return list(csv.DictReader(f))


def test_train_and_resume(data, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--preset", "tiny", "--data", str(data), "--out", str(run), "--clip-len", "12",
            "--log-every", "2", "--checkpoint-every", "2", "--no-progress", "--seed", "3"]
    assert main(args + ["--steps", "4"]) == 0
    assert torch.load(run / "checkpoint.pt", weights_only=False)["step"] == 4
    assert [r["step"] for r in rows(run)] == ["2", "4"]
    assert float(rows(run)[0]["frames_per_s"]) > 0
    assert main(args + ["--steps", "6", "--resume"]) == 0
    assert torch.load(run / "checkpoint.pt", weights_only=False)["step"] == 6
    assert [r["step"] for r in rows(run)] == ["2", "4", "6"]
    # a different configuration cannot resume this run
    assert main(args + ["--steps", "8", "--resume", "--no-gcn"]) == 2


def test_init_starts_from_a_checkpoints_weights(data, tmp_path, capsys):
    """--init: weights from another run, step 0, a new schedule; another configuration is refused."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1", "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "a"), "--steps", "2"]) == 0
    first = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    assert main(args + ["--out", str(tmp_path / "b"), "--steps", "1", "--lr", "0", "--seed", "9",
                        "--init", str(tmp_path / "a" / "checkpoint.pt")]) == 0
    second = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert second["step"] == 1
    # lr 0 (warmup from 0): the weights are the initial checkpoint's
    for k, v in first["model"].items():
        if v.dtype.is_floating_point and "running" not in k:
            assert torch.equal(v, second["model"][k]), k
    assert main(args + ["--out", str(tmp_path / "c"), "--steps", "1", "--fine-frame", "anchor",
                        "--init", str(tmp_path / "a" / "checkpoint.pt")]) == 2
    assert "fine_frame: reference there, anchor here" in capsys.readouterr().err


def test_init_may_switch_a_component_off_but_not_on(data, tmp_path, capsys):
    """The fine-tuning ablations: --init with --no-X starts from the full model's weights, less X's head
    (--no-gcn keeps every weight, only the adjacency goes); a checkpoint without X cannot add it."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--lr", "0", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    full = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    init = str(tmp_path / "a" / "checkpoint.pt")
    capsys.readouterr()
    # another seed: the weights that match come from the checkpoint, not from the same random init
    assert main(args + ["--out", str(tmp_path / "b"), "--init", init, "--no-tracker", "--no-gcn", "--seed", "9"]) == 0
    assert "switched off: gcn, tracker" in capsys.readouterr().out
    part = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert part["model_conf"]["use_tracker"] is False and part["model_conf"]["use_gcn"] is False
    assert not any(k.startswith("tracker.") for k in part["model"])
    assert any(k.startswith("tracker.") for k in full["model"])
    for k, v in part["model"].items():  # lr 0: the rest is the full model's
        if v.dtype.is_floating_point and "running" not in k:
            assert torch.equal(v, full["model"][k]), k
    assert main(args + ["--out", str(tmp_path / "c"), "--no-tracker", "--no-gcn", "--no-matcher",
                        "--init", str(tmp_path / "b" / "checkpoint.pt")]) == 0
    assert main(args + ["--out", str(tmp_path / "d"), "--init", str(tmp_path / "b" / "checkpoint.pt")]) == 2
    err = capsys.readouterr().err
    assert "trained without gcn, tracker" in err and "add --no-gcn --no-tracker" in err


def test_fine_frame_option_and_checkpoints_that_predate_it(data, tmp_path):
    """--fine-frame picks the fine offsets' frame; a checkpoint saved before the setting existed (no
    key: 'anchor') continues with --fine-frame anchor and is refused for the presets' 'reference'."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "a"), "--fine-frame", "anchor"]) == 0
    state = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    assert state["model_conf"]["fine_frame"] == "anchor"
    del state["model_conf"]["fine_frame"]
    torch.save(state, tmp_path / "old.pt")
    assert main(args + ["--out", str(tmp_path / "b"), "--fine-frame", "anchor", "--init", str(tmp_path / "old.pt")]) == 0
    assert main(args + ["--out", str(tmp_path / "c"), "--init", str(tmp_path / "old.pt")]) == 2


def test_pose_keep_prob_option(data, tmp_path, capsys):
    """--pose-keep-prob sets the pose-dropout keep probability (the paper's dropout ablation)."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "a"), "--pose-keep-prob", "0"]) == 0
    assert torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["model_conf"]["pose_keep_prob"] == 0.0
    assert main(args + ["--out", str(tmp_path / "b"), "--pose-keep-prob", "1.5"]) == 2
    assert "--pose-keep-prob must be in [0, 1]" in capsys.readouterr().err


def test_frame_coarse_weight_option(data, tmp_path, capsys):
    """--frame-coarse-weight adds the coarse loss on z_rgb (logged unweighted in coarse_frame, in the total)."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert rows(tmp_path / "a")[0]["coarse_frame"] == ""
    assert main(args + ["--out", str(tmp_path / "b"), "--frame-coarse-weight", "0.5"]) == 0
    r = rows(tmp_path / "b")[0]
    parts = sum(float(r[k]) for k in ("coarse", "fine", "track", "match"))
    assert float(r["coarse_frame"]) > 0
    assert float(r["total"]) == pytest.approx(parts + 0.5 * float(r["coarse_frame"]), rel=1e-4)
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)["train_conf"]["frame_coarse_weight"] == 0.5
    assert main(args + ["--out", str(tmp_path / "c"), "--frame-coarse-weight", "-1"]) == 2
    assert "--frame-coarse-weight must be >= 0" in capsys.readouterr().err


def test_loss_weights_option(data, tmp_path, capsys):
    """--loss-weights weighs the four losses in the total (logged unweighted); the paper's 1:1:1:1 is the default."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "a"), "--loss-weights", "1,2,0.5,0"]) == 0
    r = rows(tmp_path / "a")[0]
    expect = float(r["coarse"]) + 2 * float(r["fine"]) + 0.5 * float(r["track"])
    assert float(r["match"]) > 0 and float(r["total"]) == pytest.approx(expect, rel=1e-4)
    assert torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["train_conf"]["loss_weights"] == (1, 2, 0.5, 0)
    for bad in ("1,1,1", "1,1,1,-1", "a,b,c,d"):
        assert main(args + ["--out", str(tmp_path / "b"), "--loss-weights", bad]) == 2
        assert "--loss-weights must be four numbers >= 0" in capsys.readouterr().err


def test_skip_rgb_option(data, tmp_path):
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "a"), "--skip-rgb"]) == 0
    assert torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["model_conf"]["skip_rgb"] is True
    # another architecture: a checkpoint without it cannot start this run
    assert main(args + ["--out", str(tmp_path / "b"), "--init", str(tmp_path / "a" / "checkpoint.pt")]) == 2


def test_frame_coarse_loss_is_the_coarse_loss_of_z_rgb():
    from gabl_core.model.heads import coarse_logits
    from gabl_core.model.losses import gabl_losses

    class NoHeads:
        matcher = None
    torch.manual_seed(0)
    z_rgb, z_anchor = torch.randn(2, 5, 16), torch.randn(2, 7, 16)
    label = torch.randint(0, 7, (2, 5))
    out = {"anchor_logits": torch.randn(2, 5, 7), "z_rgb": z_rgb}
    losses = gabl_losses(NoHeads(), out, {"anchor_label": label}, None, 2.0, z_anchor)
    expect = torch.nn.functional.cross_entropy(coarse_logits(z_rgb, z_anchor[:, None]).flatten(0, 1), label.flatten())
    assert torch.allclose(losses["coarse_frame"], expect)
    assert torch.allclose(losses["total"], losses["coarse"] + 2.0 * expect)
    assert "coarse_frame" not in gabl_losses(NoHeads(), out, {"anchor_label": label})


def test_ablation_switches_train(data, tmp_path):
    run = tmp_path / "abl"
    assert main(["train", "--preset", "tiny", "--data", str(data), "--out", str(run), "--clip-len", "8",
                 "--steps", "1", "--log-every", "1", "--no-progress", "--no-gcn", "--no-regressor",
                 "--no-tracker", "--no-matcher"]) == 0
    r = rows(run)[0]
    assert r["fine"] == r["track"] == r["match"] == "" and float(r["coarse"]) > 0


def test_several_data_folders_train_together(data, tmp_path, capsys):
    """--data repeated: the cases of every folder; a case reached twice (here through a link) counts once."""
    other = make_dataset(tmp_path / "other", cases=1)
    (tmp_path / "links").mkdir()
    (tmp_path / "links" / "again").symlink_to(other / "case_0000")
    args = ["train", "--preset", "tiny", "--data", str(data), "--data", str(other), "--data", str(tmp_path / "links"),
            "--out", str(tmp_path / "run"), "--clip-len", "8", "--steps", "1", "--no-progress"]
    assert main(args) == 0
    assert "3 cases" in capsys.readouterr().out
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())["data"]
    assert recorded == [str(data), str(other), str(tmp_path / "links")]
    # a missing folder among them is named
    assert main(args[:5] + ["--data", str(tmp_path / "nowhere")] + args[9:] + ["--overwrite"]) == 2
    assert "nowhere does not exist" in capsys.readouterr().err


def test_bad_data_is_a_clear_error(tmp_path, capsys):
    assert main(["train", "--preset", "tiny", "--data", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "holds no case" in capsys.readouterr().err


def test_ddp_two_processes_gloo(data, tmp_path):
    run = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "training.train", "--preset", "tiny", "--data", str(data), "--out", str(run), "--steps", "2",
           "--clip-len", "8", "--log-every", "1", "--no-progress"]
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "2 process(es)" in p.stdout
    assert torch.load(run / "checkpoint.pt", weights_only=False)["step"] == 2


def test_paper_preset_trains_and_exports(tmp_path):
    """The real paper architecture (ResNetV2-50/18, 24 layers, 256x256) for 1 step at batch 1 and short
    clips, then exported (ONNX checked by onnx.checker)."""
    data = make_dataset(tmp_path / "data", cases=1, num_frames=8, num_anchors=16, size=64, depth_size=64)
    run = tmp_path / "run"
    assert main(["train", "--preset", "paper", "--data", str(data), "--out", str(run), "--steps", "1",
                 "--batch", "1", "--clip-len", "4", "--log-every", "1", "--no-progress"]) == 0
    assert main(["export", str(run / "checkpoint.pt"), "--out", str(tmp_path / "paper_model")]) == 0
    assert (tmp_path / "paper_model" / "frame_step.onnx").stat().st_size > 100e6


def test_soft_anchor_targets():
    """The soft coarse target peaks at the hard label, sums to 1, and is one-hot at sigma 0;
    cross-entropy against a one-hot target is the hard-label loss."""
    import numpy as np
    import torch.nn.functional as F

    from gabl_core.geometry import look_at
    from training.data import anchor_labels, soft_anchor_targets
    rng = np.random.default_rng(0)
    eye_a = np.stack([np.zeros(20), np.zeros(20), np.arange(20) * 3.0], 1)       # anchors every 3 mm on z
    A = look_at(eye_a, eye_a + [0, 0, 1], rng.uniform(0, 6, 20))
    eye = np.stack([rng.normal(0, 1, 7), rng.normal(0, 1, 7), rng.uniform(0, 57, 7)], 1)
    T = look_at(eye, eye + [0.1, 0, 1], rng.uniform(0, 6, 7))
    hard = anchor_labels(T, A, 5.0)
    soft = soft_anchor_targets(T, A, 5.0, 4.0)
    assert soft.shape == (7, 20) and np.allclose(soft.sum(1), 1) and (soft.argmax(1) == hard).all()
    assert (soft > 0.01).sum(1).min() >= 3           # neighbours a few mm away share the credit
    onehot = soft_anchor_targets(T, A, 5.0, 0.0)
    assert (onehot.argmax(1) == hard).all() and onehot.sum() == 7 and onehot.max() == 1
    logits = torch.randn(7, 20)
    assert torch.allclose(F.cross_entropy(logits, torch.as_tensor(onehot)), F.cross_entropy(logits, torch.as_tensor(hard)))


def test_coarse_loss_uses_the_soft_target():
    """gabl_losses: with anchor_target in the batch the coarse term is -sum q log p, not the hard CE."""
    import torch.nn.functional as F

    from gabl_core.model.losses import gabl_losses

    class NoHeads:
        matcher = None
    torch.manual_seed(0)
    logits = torch.randn(1, 5, 7)
    label = torch.randint(0, 7, (1, 5))
    q = torch.softmax(torch.randn(1, 5, 7), -1)
    out = {"anchor_logits": logits}
    soft = gabl_losses(NoHeads(), out, {"anchor_label": label, "anchor_target": q})["coarse"]
    hard = gabl_losses(NoHeads(), out, {"anchor_label": label})["coarse"]
    expect = -(q * F.log_softmax(logits, -1)).sum(-1).mean()
    assert torch.allclose(soft, expect) and not torch.allclose(soft, hard)
    assert torch.allclose(hard, F.cross_entropy(logits[0], label[0]))


def test_freeze_bn_keeps_the_running_statistics(data, tmp_path, capsys):
    """--freeze-bn: BatchNorm normalises with (and keeps) its running statistics, as the exported model
    does; without it training updates them. The other weights train either way."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "2"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    init = str(tmp_path / "a" / "checkpoint.pt")
    assert main(args + ["--out", str(tmp_path / "frozen"), "--init", init, "--freeze-bn"]) == 0
    assert main(args + ["--out", str(tmp_path / "free"), "--init", init]) == 0
    a, frozen, free = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=False) for r in ("a", "frozen", "free"))
    stats = [k for k in a["model"] if k.endswith("running_mean") or k.endswith("running_var")]
    assert stats, "the tiny preset has BatchNorm layers"
    assert all(torch.equal(a["model"][k], frozen["model"][k]) for k in stats)
    assert not all(torch.equal(a["model"][k], free["model"][k]) for k in stats)
    assert not torch.equal(a["model"]["null_pose"], frozen["model"]["null_pose"])
    assert frozen["train_conf"]["freeze_bn"] is True
    # from scratch the running statistics are 0 and 1: refused, with the fix
    assert main(args + ["--out", str(tmp_path / "scratch"), "--freeze-bn"]) == 2
    assert "pass --init a trained checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "scratch").exists()


def test_init_may_change_the_pose_keep_prob_but_resume_may_not(data, tmp_path):
    """The pose-dropout probability shapes training, not the weights: --init may change it."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    init = str(tmp_path / "a" / "checkpoint.pt")
    assert main(args + ["--out", str(tmp_path / "b"), "--init", init, "--pose-keep-prob", "0"]) == 0
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)["model_conf"]["pose_keep_prob"] == 0.0
    assert main(args[:-1] + ["2", "--out", str(tmp_path / "a"), "--resume", "--pose-keep-prob", "0"]) == 2


def test_init_may_split_the_log_variance(data, tmp_path, capsys):
    """--logvar-parts 2 --init a 1-log-variance checkpoint: the heads widen, both new log variances
    start at the old one and the poses are unchanged; the other way round is refused."""
    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import ModelConf
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    init = str(tmp_path / "a" / "checkpoint.pt")
    assert main(args + ["--out", str(tmp_path / "b"), "--init", init, "--logvar-parts", "2", "--lr", "0"]) == 0
    old, new = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=False) for r in "ab")
    assert new["model_conf"]["logvar_parts"] == 2
    models = []
    for state in (old, new):
        m = GABL(ModelConf.from_dict(state["model_conf"])).eval()
        m.load_state_dict(state["model"])
        models.append(m)
    x = torch.randn(3, 2 * models[0].conf.embed_dim)
    (p1, s1), (p2, s2) = models[0].regressor(x), models[1].regressor(x)
    assert torch.allclose(p1, p2) and s2.shape == (3, 2) and torch.allclose(s2, s1[:, None].expand(3, 2))
    assert main(args + ["--out", str(tmp_path / "c"), "--init", str(tmp_path / "b" / "checkpoint.pt")]) == 2
    assert "trained with 2 log variances per pose head" in (err := capsys.readouterr().err) and "--logvar-parts 2" in err


def test_precision_option(data, tmp_path, capsys):
    """--precision bf16: the forward under bfloat16 autocast; the first step's losses are fp32's to
    within bf16's rounding, the weights stay float32, and the choice is kept in the checkpoint."""
    args = ["train", "--preset", "tiny", "--data", str(data), "--clip-len", "8", "--log-every", "1",
            "--no-progress", "--steps", "1", "--seed", "3"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "b"), "--precision", "bf16"]) == 0
    from training.train import native_bf16_cpu
    # warned exactly where bfloat16 is emulated (Linux: the CPU flags say whether it is native)
    assert ("no fast bfloat16" in capsys.readouterr().err) != native_bf16_cpu()
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else None
    if flags is not None:   # oneDNN's bfloat16 kernels need AVX512 (AVX512-BF16 and AMX run them natively)
        words = set(flags.split())
        if words & {"avx512_bf16", "amx_bf16"}:
            assert native_bf16_cpu()
        if "avx512bw" not in words:
            assert not native_bf16_cpu()
    a, b = rows(tmp_path / "a")[0], rows(tmp_path / "b")[0]
    for k in ("total", "coarse", "fine", "track", "match"):
        assert float(b[k]) == pytest.approx(float(a[k]), rel=0.02), k
    state = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert state["train_conf"]["precision"] == "bf16"
    assert all(v.dtype == torch.float32 for v in state["model"].values() if v.is_floating_point())
    with pytest.raises(SystemExit):
        main(args + ["--out", str(tmp_path / "c"), "--precision", "fp16"])
    assert "invalid choice: 'fp16'" in capsys.readouterr().err


def test_bench_train_times_both_precisions(tmp_path):
    """`gabl bench train` (a rendered case, 512 anchors, short clips): a row per precision, fp32 the
    reference, and bf16's first step from the same weights and batch agreeing with it (loss within 2%,
    gradients' cosine > 0.99)."""
    from training.bench_train import BenchConf, bench_preset
    rows_ = bench_preset("realtime", BenchConf(steps=1, warmup=0, clips=1, clip_len=8), tmp_path, ("fp32", "bf16"))
    assert [r["precision"] for r in rows_] == ["fp32", "bf16"]
    assert all(r["s_per_step"] > 0 and r["frames_per_s"] > 0 for r in rows_)
    assert rows_[0]["speedup"] == 1.0 and rows_[0]["grad_cosine"] == 1.0
    assert rows_[1]["loss_rel_diff"] < 0.02 and rows_[1]["grad_cosine"] > 0.99


def test_bf16_runs_the_convolutions_in_bfloat16(data):
    """The precision reaches the model: under "bf16" the encoders' convolutions compute in bfloat16,
    under "fp32" in float32 (a switch that did nothing would pass the loss-agreement tests)."""
    import numpy as np

    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import get_preset
    from training.data import Case, ClipConf, find_cases, make_batch
    from training.train import batch_to_torch, train_step_module
    mc = get_preset("tiny")
    clip = ClipConf(clip_len=8, clips_per_batch=1)
    cases = [Case(p, mc, clip) for p in find_cases(data)]
    batch = batch_to_torch(make_batch(cases, np.random.default_rng(0), mc, clip), "cpu")
    keep = torch.zeros(batch["rgb"].shape[:2], dtype=torch.bool)
    model = GABL(mc)
    seen = []
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    hooks = [c.register_forward_hook(lambda mod, inp, out: seen.append(out.dtype)) for c in convs]
    for precision, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        seen.clear()
        losses = train_step_module(model, precision)(batch, keep, torch.Generator().manual_seed(0))
        assert seen and set(seen) == {dtype}, (precision, set(seen))
        assert losses["total"].dtype == torch.float32
    for h in hooks:
        h.remove()


def test_the_from_scratch_recipe_chains_its_two_stages_and_exports(data, tmp_path):
    """scripts/train_from_scratch.sh (the model card's planned recipe): stage A from random weights with
    batch statistics, stage B from A's weights with --freeze-bn, then the two ONNX graphs."""
    env = dict(os.environ, STEPS_A="2", STEPS_B="2", PRESET="tiny", TRAIN_ARGS="--clip-len 8", OMP_NUM_THREADS="1")
    script = REPO / "scripts" / "train_from_scratch.sh"
    res = subprocess.run(["bash", str(script), str(tmp_path / "run"), str(data)], env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    a, b = (torch.load(tmp_path / "run" / s / "checkpoint.pt", weights_only=False) for s in ("stage_a", "stage_b"))
    assert (a["step"], b["step"]) == (2, 2)
    assert a["train_conf"]["freeze_bn"] is False and b["train_conf"]["freeze_bn"] is True
    assert a["model_conf"]["pose_keep_prob"] == b["model_conf"]["pose_keep_prob"] == 0
    # B started from A: it kept A's running statistics (random weights would have 0 and 1)
    stats = [k for k in a["model"] if k.endswith("running_var")]
    assert stats and all(torch.equal(a["model"][k], b["model"][k]) for k in stats)
    assert not all(torch.equal(a["model"][k], torch.ones_like(a["model"][k])) for k in stats)
    assert {p.name for p in (tmp_path / "run" / "model").glob("*.onnx")} == {"anchor_encoder.onnx", "frame_step.onnx"}
    # run again (after an interruption): each stage with a checkpoint resumes; B goes on to its new length
    res = subprocess.run(["bash", str(script), str(tmp_path / "run"), str(data)], env=env | {"STEPS_B": "3"},
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "nothing to train" in res.stdout
    a2, b2 = (torch.load(tmp_path / "run" / s / "checkpoint.pt", weights_only=False) for s in ("stage_a", "stage_b"))
    assert (a2["step"], b2["step"]) == (2, 3) and all(torch.equal(a["model"][k], a2["model"][k]) for k in a["model"])
    # without data it says how it is called
    res = subprocess.run(["bash", str(script), str(tmp_path / "x")], env=env, capture_output=True, text=True)
    assert res.returncode == 2 and "usage: bash scripts/train_from_scratch.sh OUT DATA" in res.stderr
