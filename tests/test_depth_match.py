"""The depth match (gabl_core/runtime/depth_match.py), the depth network (gabl_core/model/depth_net.py) and
their path through `gabl train-depth`, `gabl export --depth` and the Localizer."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import model_data  # noqa: E402
import runtime_fixtures as fx  # noqa: E402

from gabl_core.errors import GablError, ModelError  # noqa: E402
from gabl_core.model.depth_conf import DepthNetConf, depth_target  # noqa: E402
from gabl_core.runtime import AnchorFilterConfig, FusionConfig, Localizer, PhotometricConfig, prepare_image  # noqa: E402
from gabl_core.runtime.depth_match import DepthMatch, DepthMatchConfig  # noqa: E402
from gabl_core.runtime.onnx_model import DEPTH_NET  # noqa: E402
from gabl_core.runtime.preprocess import to_model_input  # noqa: E402

TINY = DepthNetConf(input_size=fx.INPUT, depth_size=fx.DEPTH, width=4)
ANY = DepthMatchConfig(views_only=False)   # the test bundles have no view sets


def test_distances_are_zero_for_an_anchors_own_map_and_grow_with_scale():
    """d2 is the squared ring difference at the best roll: an anchor's own map is at distance 0 (roll 0);
    the same map twice as deep is not (the scale is kept, unlike an NCC). The roll's sign on rendered
    views: tests/test_depth_oracle.py."""
    bundle = fx.make_bundle()
    match = DepthMatch(bundle.anchor_depths, bundle.intrinsics)
    d2, roll = match.distances(bundle.anchor_depths[:3])
    assert d2.shape == roll.shape == (3, len(bundle.anchor_depths)) and np.all(d2 >= 0)
    assert list(d2.argmin(1)) == [0, 1, 2] and np.allclose(d2[[0, 1, 2], [0, 1, 2]], 0, atol=1e-3)
    assert np.allclose(roll[[0, 1, 2], [0, 1, 2]], 0)
    deeper, _ = match.distances(2 * bundle.anchor_depths[:1])
    assert deeper[0, 0] > 1.0
    score, r = match.scores(depth_target(bundle.anchor_depths[0]))     # the network's form: log(1 + d / 10)
    assert np.allclose(score, -d2[0] / DepthMatchConfig().tau, atol=1e-4) and np.allclose(r, roll[0])
    with pytest.raises(ValueError, match="tau > 0"):
        DepthMatch(bundle.anchor_depths, bundle.intrinsics, DepthMatchConfig(tau=0)).scores(depth_target(bundle.anchor_depths[0]))
    with pytest.raises(ValueError, match=r"takes \[N, 16, 16\]"):
        match.distances(np.ones((1, 8, 8)))


def test_offset_invariance_leaves_out_the_share_lam_of_the_mean_offset():
    """lam 1: a map offset by a constant (in log(1 + d / 10)) from an anchor's is at distance 0 from it; lam 0:
    n c^2; lam 0.5: half of that. The best roll does not change."""
    bundle = fx.make_bundle()
    log_d = depth_target(bundle.anchor_depths[:2]) - 0.2      # read nearer, everywhere
    top = np.log1p(DepthMatchConfig().no_hit_mm / DepthMatchConfig().depth_scale_mm)
    assert log_d.min() > 0 and log_d.max() < top                # inside the descriptor's clip
    d2 = {lam: DepthMatch(bundle.anchor_depths, bundle.intrinsics, DepthMatchConfig(offset_invariance=lam))
          .distances_log(log_d) for lam in (0.0, 0.5, 1.0)}
    n = DepthMatchConfig().rings * DepthMatchConfig().angles
    own = d2[0.0][0][[0, 1], [0, 1]]
    assert np.allclose(own, n * 0.04, rtol=1e-3)
    assert np.allclose(d2[0.5][0][[0, 1], [0, 1]], n * 0.02, rtol=1e-3)
    assert np.allclose(d2[1.0][0][[0, 1], [0, 1]], 0, atol=1e-3) and list(d2[1.0][0].argmin(1)) == [0, 1]
    assert np.array_equal(d2[0.0][1], d2[1.0][1])
    assert np.all(d2[1.0][0] <= d2[0.0][0] + 1e-9)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="offset_invariance"):
            DepthMatchConfig(offset_invariance=bad)


def test_no_hit_and_bad_numbers_read_as_far():
    bundle = fx.make_bundle()
    match = DepthMatch(bundle.anchor_depths, bundle.intrinsics)
    far = np.full((1, fx.DEPTH, fx.DEPTH), DepthMatchConfig().no_hit_mm, np.float32)
    for bad in (0.0, np.inf, np.nan, 1e6):
        assert np.allclose(match.descriptor(np.full_like(far, bad)), match.descriptor(far))
    with pytest.raises(ValueError, match="tau"):
        DepthMatchConfig(tau=-1)


def test_the_target_reads_no_hit_as_far_and_caps_it():
    d = np.array([[0.0, 5.0, 50.0, 1e4, np.inf, np.nan]], np.float32)
    assert np.allclose(depth_target(d), np.log1p(np.array([[200.0, 5.0, 50.0, 200.0, 200.0, 200.0]]) / 10), rtol=1e-6)
    bundle = fx.make_bundle()
    match = DepthMatch(bundle.anchor_depths, bundle.intrinsics)
    log_d = depth_target(bundle.anchor_depths[:2])
    assert np.allclose(match.descriptor_log(log_d), match.descriptor(bundle.anchor_depths[:2]), atol=1e-5)
    # below 0 (nearer than the lens) and NaN (no answer) read as touching and as no hit
    assert np.allclose(match.descriptor_log(np.full((1, 16, 16), -1.0)), 0)
    assert np.allclose(match.descriptor_log(np.full((1, 16, 16), np.nan)), np.log1p(20))


@pytest.fixture(scope="module")
def depth_run(tmp_path_factory):
    """`gabl train-depth` for 4 steps on two tiny cases (frames 32 px, depth maps 16 px)."""
    from gabl_core.cli import main
    root = tmp_path_factory.mktemp("depth")
    data = model_data.make_dataset(root / "data", cases=2, size=fx.INPUT, depth_size=fx.DEPTH)
    out = root / "run"
    assert main(["train-depth", "--data", str(data), "--out", str(out), "--steps", "4", "--batch", "4",
                 "--width", "4", "--no-progress"]) == 0
    return data, out


def test_train_depth_writes_checkpoint_log_and_an_onnx_graph_that_agrees_with_torch(depth_run):
    import onnxruntime as ort
    import torch

    from training.train_depth import load_net
    _, out = depth_run
    assert (out / "checkpoint.pt").is_file() and (out / DEPTH_NET).is_file()
    assert (out / "log.csv").read_text().splitlines()[-1].startswith("4,")
    net = load_net(out / "checkpoint.pt")
    assert net.conf == TINY
    with pytest.raises(GablError, match="not a `gabl train-depth` checkpoint"):
        load_net(out / "log.csv")
    x = np.random.default_rng(0).random((2, 3, fx.INPUT, fx.INPUT), np.float32)
    sess = ort.InferenceSession(str(out / DEPTH_NET), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    got = np.concatenate([sess.run(None, {"rgb": x[i:i + 1]})[0] for i in range(2)])
    # weights stored as float16 (onnx_weights.half_weights), arithmetic in float32
    assert got.shape == (2, 1, fx.DEPTH, fx.DEPTH) and np.allclose(got, ref, atol=5e-3)
    # the training frames' camera, for the check against a model's
    case = json.loads((sorted(depth_run[0].glob("case_*"))[0] / "meta.json").read_text())
    trained = json.loads(sess.get_modelmeta().custom_metadata_map["gabl_depth_camera"])
    assert trained == {k: case[k] for k in ("intrinsics", "depth_intrinsics")}


def test_half_weights_halve_the_file_and_keep_the_output(depth_run, tmp_path):
    import onnxruntime as ort
    import torch

    from training.train_depth import export_depth, load_net
    _, out = depth_run
    net = load_net(out / "checkpoint.pt")
    full, half = export_depth(net, tmp_path / "a.onnx", fp16_weights=False), export_depth(net, tmp_path / "b.onnx")
    assert half.stat().st_size < 0.6 * full.stat().st_size
    x = np.random.default_rng(1).random((1, 3, fx.INPUT, fx.INPUT), np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    a, b = (ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(None, {"rgb": x})[0] for p in (full, half))
    assert np.allclose(a, ref, atol=1e-5) and np.allclose(b, ref, atol=5e-3) and not np.array_equal(a, b)


def test_an_interrupted_run_resumed_is_the_run_uninterrupted(depth_run, tmp_path, monkeypatch):
    """Killed after its checkpoint at step 4 of 6 and resumed, the run ends with the weights and the log of
    one that was never stopped; other settings on resume, or an existing run without --resume, are refused."""
    import torch

    import training.train_depth as td
    data, _ = depth_run
    conf = td.DepthTrainConf(steps=6, batch=4, checkpoint_every=2, log_every=1)
    td.train([data], tmp_path / "whole", conf, TINY, progress=False)
    real_save = td.save

    def save_then_die(path, net, optim, step, *a):
        real_save(path, net, optim, step, *a)
        if step == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(td, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        td.train([data], tmp_path / "cut", conf, TINY, progress=False)
    monkeypatch.setattr(td, "save", real_save)
    with open(tmp_path / "cut" / "log.csv", "a") as f:   # rows after the checkpoint, as a killed run leaves them
        f.write("5,9.9,0,0\n")
    with pytest.raises(GablError, match="--resume"):
        td.train([data], tmp_path / "cut", conf, TINY, progress=False)
    with pytest.raises(GablError, match="batch 4 now 2"):
        td.train([data], tmp_path / "cut", td.DepthTrainConf(steps=6, batch=2, checkpoint_every=2, log_every=1), TINY,
                 resume=True, progress=False)
    td.train([data], tmp_path / "cut", conf, TINY, resume=True, progress=False)
    a, b = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=False)["model"] for r in ("whole", "cut"))
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-5) for k in a)
    steps = lambda r: [line.split(",")[:2] for line in (tmp_path / r / "log.csv").read_text().splitlines()]  # noqa: E731
    assert steps("cut") == steps("whole") and len(steps("whole")) == 7


def test_the_blur_augmentation_is_a_gaussian_per_image_and_resumes(depth_run, tmp_path):
    """random_blur is scipy's Gaussian (mirrored edges) at each image's own sigma, 0 leaving it as it is;
    a run with --blur-max-px records it, and a checkpoint older than the setting resumes at its default."""
    import torch
    from scipy.ndimage import gaussian_filter

    import training.train_depth as td
    x = torch.rand(3, 2, 20, 24)
    y = td.random_blur(x, torch.tensor([0.0, 0.7, 1.5]))
    assert torch.equal(y[0], x[0])
    for i, sig in ((1, 0.7), (2, 1.5)):   # one kernel radius for the batch: 3 sigma of the widest, 5 px
        want = gaussian_filter(x[i].numpy(), (0, sig, sig), mode="mirror", truncate=5 / sig)
        assert np.allclose(y[i].numpy(), want, atol=1e-5)
    assert torch.equal(td.random_blur(x, torch.zeros(3)), x)
    assert td.random_blur(x, torch.full((3,), 8.0)).shape == x.shape      # 3 sigma beyond a 20 px image

    data, _ = depth_run
    conf = td.DepthTrainConf(steps=2, batch=4, checkpoint_every=1, log_every=1, blur_max_px=2.0)
    td.train([data], tmp_path / "blur", conf, TINY, progress=False)
    assert torch.load(tmp_path / "blur" / "checkpoint.pt", weights_only=False)["train_conf"]["blur_max_px"] == 2.0
    with pytest.raises(GablError, match="blur_max_px 2.0 now 0.0"):
        td.train([data], tmp_path / "blur", td.DepthTrainConf(steps=3, batch=4), TINY, resume=True, progress=False)
    old = td.DepthTrainConf(steps=2, batch=4, checkpoint_every=1, log_every=1)
    td.train([data], tmp_path / "old", old, TINY, progress=False)
    state = torch.load(tmp_path / "old" / "checkpoint.pt", weights_only=False)
    del state["train_conf"]["blur_max_px"]                 # as a checkpoint from before the setting
    torch.save(state, tmp_path / "old" / "checkpoint.pt")
    td.train([data], tmp_path / "old", old, TINY, resume=True, progress=False)   # not refused
    # the blur is applied: the same seed and batches without it train other weights
    a, b = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=False)["model"] for r in ("blur", "old"))
    assert not all(torch.allclose(a[k].float(), b[k].float()) for k in a)
    from gabl_core.cli import main
    for bad in ("-1", "9", "nan"):
        assert main(["train-depth", "--data", str(data), "--out", str(tmp_path / "bad"), "--blur-max-px", bad]) == 2
    assert not (tmp_path / "bad").exists()


def test_init_starts_a_fine_tune_from_another_runs_weights(depth_run, tmp_path):
    """--init: the weights of another run, a fresh optimiser and step 0 (recorded, so a resume keeps it); a
    network of another width or an unreadable file is refused before any frame is read."""
    import torch

    import training.train_depth as td
    data, run = depth_run
    conf = td.DepthTrainConf(steps=1, batch=4, lr=1e-12, warmup=1, init=str(run / "checkpoint.pt"))
    td.train([data], tmp_path / "ft", conf, TINY, progress=False)
    a = torch.load(run / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "ft" / "checkpoint.pt", weights_only=False)
    assert b["step"] == 1 and b["train_conf"]["init"] == conf.init
    weights = [k for k in a["model"] if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert all(torch.allclose(a["model"][k].float(), b["model"][k].float(), atol=1e-6) for k in weights)
    fresh = td.DepthTrainConf(steps=1, batch=4, lr=1e-12, warmup=1)
    td.train([data], tmp_path / "fresh", fresh, TINY, progress=False)
    c = torch.load(tmp_path / "fresh" / "checkpoint.pt", weights_only=False)["model"]
    assert not all(torch.allclose(a["model"][k].float(), c[k].float()) for k in c)
    from dataclasses import replace
    with pytest.raises(GablError, match="network of other settings.*width 4 here 8"):
        td.train([data], tmp_path / "wide", conf, replace(TINY, width=8), progress=False)
    with pytest.raises(GablError, match="not a readable `gabl train-depth` checkpoint"):
        td.train([data], tmp_path / "none", replace(conf, init=str(tmp_path / "missing.pt")), TINY, progress=False)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    state["model"] = {k: v for k, v in state["model"].items() if not k.startswith(next(iter(state["model"])))}
    torch.save(state, tmp_path / "partial.pt")   # a layer missing: refused before any frame is read
    with pytest.raises(GablError, match="its weights do not fit this network"):
        td.train([data], tmp_path / "part", replace(conf, init=str(tmp_path / "partial.pt")), TINY, progress=False)
    assert not any((tmp_path / d).exists() for d in ("wide", "none", "part"))


def test_train_depth_refuses_cases_of_other_sizes(depth_run, tmp_path):
    from gabl_core.cli import main
    data, _ = depth_run
    other = model_data.make_case(tmp_path / "big" / "case_0000", seed=0, size=64, depth_size=32)
    assert main(["train-depth", "--data", str(data), "--data", str(other.parent), "--out", str(tmp_path / "r"),
                 "--width", "4", "--steps", "1"]) == 2
    # the same sizes, another camera (a wider --fov): refused, naming it
    wide = model_data.make_case(tmp_path / "wide" / "case_0000", seed=0, size=fx.INPUT, depth_size=fx.DEPTH)
    meta = json.loads((wide / "meta.json").read_text())
    meta["intrinsics"]["fx"] *= 0.8
    (wide / "meta.json").write_text(json.dumps(meta))
    from training.train_depth import load_frames
    with pytest.raises(GablError, match="camera differs from that of .*case_0000.*intrinsics fx"):
        load_frames([data, wide.parent], TINY)


@pytest.fixture(scope="module")
def depth_model(depth_run, tmp_path_factory):
    """The tiny contract model with the trained depth network copied in (as `gabl export --depth` does)."""
    import shutil
    _, out = depth_run
    model = fx.export_tiny_model(tmp_path_factory.mktemp("m") / "tiny")
    shutil.copyfile(out / DEPTH_NET, model / DEPTH_NET)
    return model


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [prepare_image(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), fx.INPUT) for _ in range(n)]


def test_the_localizer_adds_the_depth_score_and_can_be_switched_off(depth_model):
    """With depth_net.onnx in the model folder the network's depth is matched against the anchors, and
    -d2 / tau joins the logits (filter and photometric match off: their argmax); a tiny tau makes the
    depth match decide; tau 0 (or no depth_net.onnx) is the model alone."""
    import onnxruntime as ort
    bundle = fx.make_bundle()
    off, nophoto = AnchorFilterConfig(enabled=False), PhotometricConfig(weight=0.0)
    on = Localizer(depth_model, bundle, anchor_filter=off, photometric=nophoto, depth_match=DepthMatchConfig(tau=1e-3, views_only=False))
    alone = Localizer(depth_model, bundle, anchor_filter=off, photometric=nophoto, depth_match=DepthMatchConfig(tau=0, views_only=False))
    assert on.depth_match is not None and alone.depth_match is None
    # by default only on a prior with view sets: this one has none, and the status says how to get one
    plain = Localizer(depth_model, bundle)
    assert plain.depth_match is None and "--views 12x4,24x4" in plain.depth_match_status()
    assert on.depth_match_status() == "depth match on (tau 0.001)" and "tau 0" in alone.depth_match_status()
    assert "no depth_net.onnx" in Localizer(fx.export_tiny_model(depth_model.parent / "bare"), bundle,
                                            depth_match=ANY).depth_match_status()
    sess = ort.InferenceSession(str(depth_model / DEPTH_NET), providers=["CPUExecutionProvider"])
    match = DepthMatch(bundle.anchor_depths, bundle.intrinsics)
    moved = 0
    for rgb in frames(6, seed=3):
        a, b = on.step(rgb), alone.step(rgb)
        assert a.anchor_model == b.anchor_model == b.anchor
        d2, _ = match.distances_log(sess.run(None, {"rgb": to_model_input(rgb)})[0][:, 0])
        assert a.anchor == int(d2[0].argmin())
        moved += a.anchor != b.anchor
    assert moved >= 1


def test_the_depth_roll_turns_the_selected_anchor_when_asked(depth_model):
    from scipy.spatial.transform import Rotation
    bundle = fx.make_bundle()
    rolled = Localizer(depth_model, bundle, depth_match=DepthMatchConfig(roll=True, views_only=False))
    plain = Localizer(depth_model, bundle, depth_match=DepthMatchConfig(roll=False, views_only=False))
    for rgb in frames(3, seed=6):
        r, p = rolled.step(rgb), plain.step(rgb)
        assert r.anchor == p.anchor and np.allclose(r.T_detect[:3, 3], p.T_detect[:3, 3])
        log_depth = rolled.depth_sess.run(None, {"rgb": to_model_input(rgb)})[0][0, 0]
        turn = Rotation.from_rotvec([0, 0, rolled.depth_match.scores(log_depth)[1][r.anchor]]).as_matrix()
        assert np.allclose(r.T_detect[:3, :3], bundle.anchor_poses[r.anchor, :3, :3] @ turn)


def test_a_broken_or_mismatched_depth_network_is_a_model_error(depth_model, depth_run, tmp_path):
    import shutil
    bundle = fx.make_bundle()
    bad = tmp_path / "bad"
    shutil.copytree(depth_model, bad)
    (bad / DEPTH_NET).write_bytes(b"not onnx")
    with pytest.raises(ModelError, match="depth_match_tau:=0"):
        Localizer(bad, bundle, depth_match=ANY)
    assert Localizer(bad, bundle, depth_match=DepthMatchConfig(tau=0)).depth_match is None   # off: not read
    other = tmp_path / "other"
    shutil.copytree(depth_model, other)
    from gabl_core.model.depth_net import DepthNet
    from training.train_depth import export_depth
    export_depth(DepthNet(DepthNetConf(input_size=64, depth_size=32, width=4)), other / DEPTH_NET)
    with pytest.raises(ModelError, match="64 px frames"):
        Localizer(other, bundle, depth_match=ANY)
    # the model's sizes, trained for another camera: refused by the Localizer and by `gabl export --depth`
    from gabl_core.camera import Intrinsics
    from training.export import check_depth_net
    wide = {"intrinsics": Intrinsics.snrlab().scaled(fx.INPUT).to_dict(),
            "depth_intrinsics": Intrinsics.snrlab().scaled(fx.DEPTH).to_dict()}
    wide["intrinsics"]["fx"] *= 0.8
    export_depth(DepthNet(TINY), other / DEPTH_NET, camera=wide)
    with pytest.raises(ModelError, match="another camera.*intrinsics fx"):
        Localizer(other, bundle, depth_match=ANY)
    from gabl_core.model.presets import get_preset
    with pytest.raises(ModelError, match="another camera"):
        check_depth_net(other / DEPTH_NET, get_preset("tiny"))
    export_depth(DepthNet(TINY), other / DEPTH_NET)   # a file that records no camera is taken (older runs)
    assert Localizer(other, bundle, depth_match=ANY).depth_match is not None


def test_export_copies_the_depth_network_after_checking_it(depth_run, tmp_path):
    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import get_preset
    from training.export import check_depth_net, export_model
    _, out = depth_run
    model = GABL(get_preset("tiny"))
    path = export_model(model, tmp_path / "model", depth=out / DEPTH_NET)
    assert (path / DEPTH_NET).read_bytes() == (out / DEPTH_NET).read_bytes()
    with pytest.raises(GablError, match="is not an ONNX file"):
        check_depth_net(out / "checkpoint.pt", model.conf)
    import shutil
    renamed = shutil.copyfile(out / DEPTH_NET, tmp_path / "depth_run2.onnx")   # any name: copied in under its own
    path = export_model(model, tmp_path / "model2", depth=renamed)
    assert (path / DEPTH_NET).read_bytes() == renamed.read_bytes()


def test_a_re_export_without_depth_says_it_dropped_the_network(depth_run, tmp_path, capsys):
    from gabl_core.cli import main
    _, out = depth_run
    model = tmp_path / "model"
    base = ["export", "--untrained", "--preset", "tiny", "--out", str(model)]
    assert main(base + ["--depth", str(out / DEPTH_NET)]) == 0 and (model / DEPTH_NET).is_file()
    capsys.readouterr()
    assert main(base) == 0 and not (model / DEPTH_NET).exists()
    assert f"previous {DEPTH_NET} is gone" in capsys.readouterr().err
    assert main(base) == 0 and "is gone" not in capsys.readouterr().err        # nothing to drop the second time
    assert main(["train-depth", "--data", str(out), "--out", str(out / "log.csv")]) == 2   # --out a file


def test_bench_model_times_the_depth_network_and_the_match():
    from training.bench_model import bench_depth
    net, match = bench_depth((32, 32), (16, 16), anchors=16, threads=1, n=3)
    assert net["step"] == "depth network 32x32 -> 16x16 (onnxruntime, 1 threads)"
    assert match["step"] == "depth match vs K=16 anchors at 16x16"
    assert all(0 < r["p50_ms"] <= r["p99_ms"] for r in (net, match))


def test_a_non_finite_depth_is_a_model_error_and_loses_only_that_frame(tmp_path):
    import torch

    from gabl_core.model.depth_net import DepthNet
    from training.train_depth import export_depth
    model = fx.export_tiny_model(tmp_path / "tiny")
    net = DepthNet(TINY)
    with torch.no_grad():
        net.head.bias.fill_(float("nan"))
    export_depth(net, model / DEPTH_NET)
    loc = Localizer(model, fx.make_bundle(), depth_match=ANY)
    rgb = frames(1)[0]
    with pytest.raises(ModelError, match="depth network .* non-finite"):
        loc.step(rgb)
    assert loc.position == 0 and loc.anchor_filter.belief is None     # nothing moved on


def test_evaluate_passes_the_depth_flags_and_refuses_bad_ones(depth_model, tmp_path, capsys):
    """--depth-tau and --depth-roll reach the Localizer; the JSON says whether the match ran."""
    import json

    from gabl_core.cli import main
    case = model_data.make_case(tmp_path / "case_0000", seed=1, num_frames=6, size=fx.INPUT, depth_size=fx.DEPTH)
    runs = {}
    for args in ([], ["--depth-roll"], ["--depth-tau", "0"]):
        assert main(["evaluate", "--model", str(depth_model), "--data", str(case), "--json", "--no-depth-views-only",
                     *args]) == 0
        runs[" ".join(args)] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert runs[""]["depth_match"]["active"] and runs[""]["depth_match"]["tau"] == 3.0
    assert runs["--depth-roll"]["depth_match"]["roll"] and not runs["--depth-tau 0"]["depth_match"]["active"]
    rot = {k: [r["ATE_rot"] for r in v["rows"] if r["estimate"] == "detect"][0] for k, v in runs.items()}
    pos = {k: [r["ATE_trans"] for r in v["rows"] if r["estimate"] == "detect"][0] for k, v in runs.items()}
    assert rot[""] != rot["--depth-roll"] and pos[""] == pos["--depth-roll"]
    assert main(["evaluate", "--model", str(depth_model), "--data", str(case), "--depth-tau", "-1"]) == 2
    assert main(["evaluate", "--model", str(depth_model), "--data", str(case), "--depth-offset-invariance", "2"]) == 2
    assert main(["evaluate", "--model", str(depth_model), "--data", str(case), "--json", "--no-depth-views-only",
                 "--depth-offset-invariance", "0.5"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["depth_match"]["offset_invariance"] == 0.5
    assert main(["evaluate", "--model", str(depth_model), "--data", str(case), "--depth-roll", "--roll-filter"]) == 2
    assert "--roll-filter filters the photometric match's roll" in capsys.readouterr().err


def test_by_default_the_match_runs_on_a_prior_with_view_sets(depth_model):
    from test_view_sets import _view_bundle
    views = _view_bundle(fx.make_bundle())
    assert views.view_sets > 1
    loc = Localizer(depth_model, views)
    assert loc.depth_match is not None and loc.depth_match._FA.shape[-1] == views.num_anchors
    out = loc.step(frames(1)[0])
    assert 0 <= out.anchor < views.num_anchors


def _tube_bundle():
    """fx.make_bundle() with a surface: a tube of 6 mm radius around the Y's trachea."""
    from dataclasses import replace as dc_replace

    import trimesh

    from gabl_core.prior.build import surface_samples
    tube = trimesh.creation.cylinder(radius=6.0, segment=[[0, 0, -5], [0, 0, 65]], sections=32)
    return dc_replace(fx.make_bundle(), **dict(zip(("surface_points", "surface_normals"), surface_samples(tube))))


def test_the_wall_alignment_runs_where_the_prior_has_a_surface_and_leaves_the_papers_path_as_it_was(depth_model):
    """With a surface in the prior (a tube around the Y's trachea) and depth_net.onnx in the folder, each output
    is the paper's fused pose or the previous output fitted to the wall (which one, and its residual, in the
    result); the paper's fused pose is the one a Localizer without the alignment outputs, frame by frame; the
    status says why the alignment is off where it is; reset forgets the tracked pose."""
    from gabl_core.runtime.wall_align import WallAlignConfig
    plain_bundle, bundle = fx.make_bundle(), _tube_bundle()
    # The tiny network's depth is untrained: take every pixel of its 16 x 16 map, however far.
    wide = WallAlignConfig(stride=1, max_depth_mm=1e3, max_distance_mm=1e3)
    on = Localizer(depth_model, bundle, depth_match=ANY, wall_align=wide)
    off = Localizer(depth_model, bundle, depth_match=ANY, wall_align=WallAlignConfig(enabled=False))
    assert on.wall_align_status().startswith("wall alignment on") and off.wall_tracker is None
    assert "(disabled)" in off.wall_align_status()
    assert "gabl prior add-surface" in Localizer(depth_model, plain_bundle, depth_match=ANY).wall_align_status()
    assert "no depth_net.onnx" in Localizer(fx.export_tiny_model(depth_model.parent / "bare2"), bundle,
                                            depth_match=ANY).wall_align_status()
    seen = set()
    for rgb in frames(8, seed=4):
        a, b = on.step(rgb), off.step(rgb)
        assert np.allclose(a.T_fused, b.T_ct_cam) and b.aligned == "off" and np.isnan(b.wall_rms_mm)
        seen.add(a.aligned)
        if a.aligned != "off":
            assert np.isfinite(a.wall_rms_mm) and np.allclose(a.T_ct_cam[:3, :3] @ a.T_ct_cam[:3, :3].T, np.eye(3))
            assert on.wall_tracker.previous is not None and np.array_equal(on.wall_tracker.previous, a.T_ct_cam)
    assert seen & {"detect", "previous"}
    on.reset()
    assert on.wall_tracker.previous is None


def test_evaluate_reports_the_pose_before_the_alignment_where_it_ran(depth_model, tmp_path, capsys):
    """`gabl evaluate`: an "unaligned" row (the paper's fused pose) beside the output where the alignment ran,
    none with --no-wall-align; the JSON says whether it was active. The paper's rows (unaligned = fused without
    the alignment, detect, track) are the same either way."""
    from training.evaluate import main
    fx.write_case(tmp_path / "set", _tube_bundle(), n=6, size=fx.INPUT)
    rows = {}
    for flag in ("--wall-align", "--no-wall-align"):
        assert main(["--data", str(tmp_path / "set"), "--model", str(depth_model), "--json", flag,
                     "--wall-max-depth-mm", "1000"]) == 0
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        rows[flag] = ({r["estimate"] for r in out["rows"]}, out["wall_align"]["active"],
                      {r["estimate"]: r["ATE_trans"] for r in out["rows"] if r["case"] == "mean"})
    assert "unaligned" in rows["--wall-align"][0] and rows["--wall-align"][1] is True
    assert "unaligned" not in rows["--no-wall-align"][0] and rows["--no-wall-align"][1] is False
    on, off = rows["--wall-align"][2], rows["--no-wall-align"][2]
    assert on["unaligned"] == pytest.approx(off["fused"]) and on["track"] == pytest.approx(off["track"])
    assert on["detect"] == pytest.approx(off["detect"])



def test_evaluate_passes_the_wall_alignments_options(depth_model, tmp_path, capsys):
    """--wall-predict, --wall-redetect-iterations, --wall-challenger, --wall-outlier-mm, --wall-evidence-frames and
    --wall-free-space-mm and --wall-axis-gain reach the runtime's config (the JSON's "wall_align"); negative numbers
    are refused with the fix."""
    from gabl_core.errors import GablError
    from training.evaluate import main
    fx.write_case(tmp_path / "set", _tube_bundle(), n=3, size=fx.INPUT)
    args = ["--data", str(tmp_path / "set"), "--model", str(depth_model), "--json", "--wall-max-depth-mm", "1000"]
    assert main(args + ["--wall-predict", "--wall-redetect-iterations", "20", "--wall-challenger",
                        "--wall-outlier-mm", "4", "--wall-evidence-frames", "15", "--wall-free-space-mm", "3"]) == 0
    conf = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["wall_align"]
    assert (conf["predict_motion"], conf["redetect_iterations"], conf["challenger"], conf["outlier_mm"],
            conf["evidence_frames"], conf["free_space_mm"]) == (True, 20, True, 4.0, 15, 3.0)
    assert main(args + ["--wall-axis-gain", "0.1"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["wall_align"]["axis_gain"] == 0.1
    with pytest.raises(GablError, match="evidence_frames") as e:   # the two rules do not run together
        main(args + ["--wall-axis-gain", "0.1", "--wall-evidence-frames", "15"])
    assert "not with --wall-evidence-frames" in e.value.fix
    for flag, field in (("--wall-redetect-iterations", "redetect_iterations"), ("--wall-outlier-mm", "outlier_mm"),
                        ("--wall-evidence-frames", "evidence_frames"), ("--wall-free-space-mm", "free_space_mm"),
                        ("--wall-axis-gain", "axis_gain")):
        with pytest.raises(GablError, match=field) as e:
            main(args + [flag, "-1"])
        assert flag in e.value.fix


def test_evaluate_pools_only_the_estimates_every_case_has(depth_model, tmp_path, capsys):
    """One case's prior with a surface, one without: the mean rows leave "unaligned" out instead of failing."""
    from training.evaluate import main
    fx.write_case(tmp_path / "set", _tube_bundle(), n=4, size=fx.INPUT, name="case_0000")
    fx.write_case(tmp_path / "set", fx.make_bundle(), n=4, size=fx.INPUT, name="case_0001")
    assert main(["--data", str(tmp_path / "set"), "--model", str(depth_model), "--json", "--wall-max-depth-mm", "1000"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    per_case = {(r["case"], r["estimate"]) for r in out["rows"]}
    assert ("case_0000", "unaligned") in per_case and ("case_0001", "unaligned") not in per_case
    assert ("mean", "unaligned") not in per_case and ("mean", "fused") in per_case


def _wide():
    """The tiny network's depth is untrained: every pixel of its 16 x 16 map, however far, takes part."""
    from gabl_core.runtime.wall_align import WallAlignConfig
    return WallAlignConfig(stride=1, max_depth_mm=1e3, max_distance_mm=1e3)


def test_run_case_keeps_the_papers_rows_where_the_alignment_moves_the_output(depth_model, tmp_path):
    """Where the alignment moves the output, the evaluator's unaligned poses and its tracker-alone chain are those
    of the run without it (the tracker's offsets are relative to the paper's fused pose, not the output)."""
    from gabl_core.runtime.wall_align import WallAlignConfig
    from training.evaluate import run_case
    case = fx.write_case(tmp_path / "set", _tube_bundle(), n=6, size=fx.INPUT)
    on = run_case(case, depth_model, wall_align=_wide())
    off = run_case(case, depth_model, wall_align=WallAlignConfig(enabled=False))
    assert off.T_unaligned is None and not np.allclose(on.T_fused, off.T_fused, atol=1e-3)
    np.testing.assert_allclose(on.T_unaligned, off.T_fused, atol=1e-6)
    np.testing.assert_allclose(on.T_track_only, off.T_track_only, atol=1e-6)


def test_a_frame_that_fails_after_the_alignment_leaves_the_tracker_as_it_was(depth_model):
    """A failure past the wall tracker's update (here the branch lookup) puts its state back: the next frame
    gives what it gives when the failed frame never came."""
    rgbs = frames(3, seed=5)
    ref = Localizer(depth_model, _tube_bundle(), depth_match=ANY, wall_align=_wide())
    ref.step(rgbs[0])
    want = ref.step(rgbs[2]).T_ct_cam
    loc = Localizer(depth_model, _tube_bundle(), depth_match=ANY, wall_align=_wide())
    loc.step(rgbs[0])
    before = loc.wall_tracker.state()
    nodes = loc._nodes
    loc._nodes = None   # the branch lookup after the alignment raises
    with pytest.raises(AttributeError):
        loc.step(rgbs[1])
    assert all(a is b for a, b in zip(loc.wall_tracker.state(), before))
    loc._nodes = nodes
    np.testing.assert_allclose(loc.step(rgbs[2]).T_ct_cam, want, atol=1e-6)


def test_the_localizer_gives_the_wall_tracker_the_pose_trackers_offset(depth_model):
    """Each frame the wall tracker gets the pose tracker's offset, T_prev^-1 T_track (T_prev: the paper's fused
    pose of the frame before; none on the first frame), and with predict_motion the output moves by it: a
    WallTracker replayed on the same inputs without the offsets gives other outputs."""
    from dataclasses import replace

    from gabl_core.runtime.wall_align import WallTracker
    loc = Localizer(depth_model, _tube_bundle(), depth_match=ANY, wall_align=replace(_wide(), predict_motion=True))
    calls, update = [], loc.wall_tracker.update
    loc.wall_tracker.update = lambda *args: calls.append(args) or update(*args)   # the real update, its inputs kept
    outs = [loc.step(rgb) for rgb in frames(6, seed=6)]
    assert calls[0][2] is None
    for i in range(1, len(outs)):
        np.testing.assert_allclose(calls[i][2], np.linalg.solve(outs[i - 1].T_fused, outs[i].T_track), atol=1e-9)
    T_out = np.stack([o.T_ct_cam for o in outs])
    replay, still = WallTracker(loc.wall_tracker.wall), WallTracker(loc.wall_tracker.wall)
    np.testing.assert_allclose(np.stack([replay.update(*args)[0] for args in calls]), T_out, atol=1e-9)
    assert not np.allclose(np.stack([still.update(T, D)[0] for T, D, _ in calls]), T_out, atol=1e-3)


def test_set_pose_starts_the_tracking_from_a_given_pose_and_refuses_a_bad_one(depth_model):
    """Localizer.set_pose (a registration; the node's /initialpose): the next frame tracks from the given pose, the
    paper's tracker with no offset for that frame (its tracked pose is the given one) and the wall alignment from
    it (the tiny network's depth is untrained: where its fit lands is not checked); with the alignment off, the output is the given pose where the fusion tracks. A non-rigid or misshapen
    pose, or a bad covariance, is refused with the fix and changes nothing."""
    from gabl_core.runtime.wall_align import WallAlignConfig
    bundle = _tube_bundle()
    given = np.eye(4)
    given[:3, 3] = [1.0, -1.0, 30.0]   # in the tube, 30 mm up
    rgb = frames(1, seed=9)[0]
    on = Localizer(depth_model, bundle, depth_match=ANY, wall_align=_wide())
    on.set_pose(given)
    assert np.array_equal(on.wall_tracker.previous, given)
    a = on.step(rgb)
    assert np.allclose(a.T_track, given) and a.position == 0
    # The wall alignment fitted the given pose (the first frame's output is otherwise the re-detection's fit).
    assert a.aligned == "previous" and Localizer(depth_model, bundle, depth_match=ANY,
                                                 wall_align=_wide()).step(rgb).aligned == "detect"
    off = Localizer(depth_model, bundle, depth_match=ANY, wall_align=WallAlignConfig(enabled=False),
                    fusion=FusionConfig(base_mm=0.0))   # tau 0: the fusion tracks whenever the two differ
    off.set_pose(given)
    b = off.step(rgb)
    assert b.mode == "track" and np.allclose(b.T_ct_cam, given)
    assert not np.allclose(Localizer(depth_model, bundle, depth_match=ANY, wall_align=WallAlignConfig(
        enabled=False)).step(rgb).T_ct_cam, given)   # without it, the first frame is the detection
    shear = given.copy()
    shear[0, 1] = 0.5
    flip, row = np.diag([1.0, 1.0, -1.0, 1.0]), given.copy()
    row[3, 0] = 1.0
    asym = np.eye(6)
    asym[0, 1] = 0.5
    for bad, kw in ((np.eye(3), {}), (shear, {}), (np.full((4, 4), np.nan), {}), (flip, {}), (row, {}),
                    ("abc", {}), (given, {"covariance": np.eye(3)}), (given, {"covariance": asym}),
                    (given, {"covariance": -np.eye(6)})):
        before = (off.T_prev.copy(), off.fusion.started)
        with pytest.raises(GablError, match="set_pose") as e:
            off.set_pose(bad, **kw)
        assert e.value.fix and np.array_equal(off.T_prev, before[0]) and off.fusion.started == before[1]


def test_evaluate_start_from_truth_gives_the_first_true_pose(depth_model, tmp_path, capsys):
    """gabl evaluate --start-from-truth: the JSON says so, and the first frame is tracked from the true pose (the
    output and the tracker-only row both start there)."""
    from training.evaluate import main, run_case
    fx.write_case(tmp_path / "set", _tube_bundle(), n=3, size=fx.INPUT)
    assert main(["--data", str(tmp_path / "set"), "--model", str(depth_model), "--json", "--start-from-truth"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["start_from_truth"] is True
    case = tmp_path / "set" / "case_0000"
    from gabl_core.runtime.wall_align import WallAlignConfig
    run = run_case(case, depth_model, wall_align=WallAlignConfig(enabled=False), start_from_truth=True,
                   fusion=FusionConfig(base_mm=0.0))
    assert np.allclose(run.T_fused[0], run.T_gt[0]) and np.allclose(run.T_track_only[0], run.T_gt[0])
