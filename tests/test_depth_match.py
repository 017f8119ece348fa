"""The depth match (gabl_core/runtime/depth_match.py), the depth network (gabl_core/model/depth_net.py) and
their path through `gabl train-depth`, `gabl export --depth` and the Localizer."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import model_data  # noqa: E402
import runtime_fixtures as fx  # noqa: E402

from gabl_core.errors import GablError, ModelError  # noqa: E402
from gabl_core.model.depth_conf import DepthNetConf, depth_from_output, depth_target  # noqa: E402
from gabl_core.runtime import AnchorFilterConfig, Localizer, PhotometricConfig, prepare_image  # noqa: E402
from gabl_core.runtime.depth_match import DepthMatch, DepthMatchConfig  # noqa: E402
from gabl_core.runtime.onnx_model import DEPTH_NET  # noqa: E402

TINY = DepthNetConf(input_size=fx.INPUT, depth_size=fx.DEPTH, width=4)


def test_distances_are_zero_for_an_anchors_own_map_at_any_roll_and_grow_with_scale():
    """d2 is the squared ring difference at the best roll: an anchor's own map, turned by whole bins, is at
    distance 0 with that roll; the same map twice as deep is not (the scale is kept, unlike an NCC)."""
    bundle = fx.make_bundle()
    match = DepthMatch(bundle.anchor_depths, bundle.intrinsics)
    d2, roll = match.distances(bundle.anchor_depths[:3])
    assert d2.shape == roll.shape == (3, len(bundle.anchor_depths)) and np.all(d2 >= 0)
    assert list(d2.argmin(1)) == [0, 1, 2] and np.allclose(d2[[0, 1, 2], [0, 1, 2]], 0, atol=1e-3)
    deeper, _ = match.distances(2 * bundle.anchor_depths[:1])
    assert deeper[0, 0] > 1.0
    score, r = match.scores(bundle.anchor_depths[0])
    assert np.allclose(score, -d2[0] / DepthMatchConfig().tau) and np.allclose(r, roll[0])


def test_no_hit_and_bad_numbers_read_as_far():
    bundle = fx.make_bundle()
    match = DepthMatch(bundle.anchor_depths, bundle.intrinsics)
    far = np.full((1, fx.DEPTH, fx.DEPTH), DepthMatchConfig().no_hit_mm, np.float32)
    for bad in (0.0, np.inf, np.nan, 1e6):
        assert np.allclose(match.descriptor(np.full_like(far, bad)), match.descriptor(far))
    with pytest.raises(ValueError, match="tau"):
        DepthMatchConfig(tau=-1)


def test_the_target_and_its_inverse():
    d = np.array([[0.0, 5.0, 50.0, 1e4]], np.float32)
    t = depth_target(d)
    assert np.allclose(depth_from_output(t), [[200.0, 5.0, 50.0, 200.0]], rtol=1e-5)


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
    x = np.random.default_rng(0).random((2, 3, fx.INPUT, fx.INPUT), np.float32)
    sess = ort.InferenceSession(str(out / DEPTH_NET), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    got = np.concatenate([sess.run(None, {"rgb": x[i:i + 1]})[0] for i in range(2)])
    assert got.shape == (2, 1, fx.DEPTH, fx.DEPTH) and np.allclose(got, ref, atol=1e-4)


def test_train_depth_resumes_and_refuses_to_overwrite(depth_run, tmp_path):
    from gabl_core.cli import main
    from training.train_depth import DepthTrainConf, train
    data, out = depth_run
    with pytest.raises(GablError, match="--resume"):
        train([data], out, DepthTrainConf(steps=4, batch=4), TINY, progress=False)
    train([data], out, DepthTrainConf(steps=6, batch=4), TINY, resume=True, progress=False)
    assert (out / "log.csv").read_text().splitlines()[-1].startswith("6,")
    bad = model_data.make_case(tmp_path / "big" / "case_0000", seed=0, size=48, depth_size=16)
    assert main(["train-depth", "--data", str(bad.parent), "--out", str(tmp_path / "r"), "--width", "4"]) == 2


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
    on = Localizer(depth_model, bundle, anchor_filter=off, photometric=nophoto, depth_match=DepthMatchConfig(tau=1e-3))
    alone = Localizer(depth_model, bundle, anchor_filter=off, photometric=nophoto, depth_match=DepthMatchConfig(tau=0))
    assert on.depth_match is not None and alone.depth_match is None
    sess = ort.InferenceSession(str(depth_model / DEPTH_NET), providers=["CPUExecutionProvider"])
    match = DepthMatch(bundle.anchor_depths, bundle.intrinsics)
    moved = 0
    for rgb in frames(6, seed=3):
        a, b = on.step(rgb), alone.step(rgb)
        assert a.anchor_model == b.anchor_model == b.anchor
        x = rgb.transpose(2, 0, 1)[None].astype(np.float32) / 255
        d2, _ = match.distances(depth_from_output(sess.run(None, {"rgb": x})[0][:, 0], TINY))
        assert a.anchor == int(d2[0].argmin())
        moved += a.anchor != b.anchor
    assert moved >= 1


def test_the_depth_roll_turns_the_selected_anchor_when_asked(depth_model):
    from scipy.spatial.transform import Rotation
    bundle = fx.make_bundle()
    rolled = Localizer(depth_model, bundle, depth_match=DepthMatchConfig(roll=True))
    plain = Localizer(depth_model, bundle, depth_match=DepthMatchConfig(roll=False))
    for rgb in frames(3, seed=6):
        r, p = rolled.step(rgb), plain.step(rgb)
        assert r.anchor == p.anchor and np.allclose(r.T_detect[:3, 3], p.T_detect[:3, 3])
        depth = depth_from_output(rolled.depth_sess.run(None, {"rgb": rgb.transpose(2, 0, 1)[None].astype(np.float32) / 255})[0][0, 0], TINY)
        turn = Rotation.from_rotvec([0, 0, rolled.depth_match.scores(depth)[1][r.anchor]]).as_matrix()
        assert np.allclose(r.T_detect[:3, :3], bundle.anchor_poses[r.anchor, :3, :3] @ turn)


def test_a_broken_or_mismatched_depth_network_is_a_model_error(depth_model, depth_run, tmp_path):
    import shutil
    bundle = fx.make_bundle()
    bad = tmp_path / "bad"
    shutil.copytree(depth_model, bad)
    (bad / DEPTH_NET).write_bytes(b"not onnx")
    with pytest.raises(ModelError, match=DEPTH_NET):
        Localizer(bad, bundle)
    assert Localizer(bad, bundle, depth_match=DepthMatchConfig(tau=0)).depth_match is None   # off: not read
    other = tmp_path / "other"
    shutil.copytree(depth_model, other)
    from gabl_core.model.depth_net import DepthNet
    from training.train_depth import export_depth
    export_depth(DepthNet(DepthNetConf(input_size=64, depth_size=32, width=4)), other / DEPTH_NET)
    with pytest.raises(ModelError, match="64 px frames"):
        Localizer(other, bundle)


def test_export_copies_the_depth_network_after_checking_it(depth_run, tmp_path):
    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import get_preset
    from training.export import check_depth_net, export_model
    _, out = depth_run
    model = GABL(get_preset("tiny"))
    path = export_model(model, tmp_path / "model", depth=out / DEPTH_NET)
    assert (path / DEPTH_NET).read_bytes() == (out / DEPTH_NET).read_bytes()
    with pytest.raises(GablError, match="is not a depth_net.onnx"):
        check_depth_net(out / "checkpoint.pt", model.conf)


def test_bench_model_times_the_depth_network_and_the_match():
    from training.bench_model import bench_depth
    net, match = bench_depth((32, 32), (16, 16), anchors=16, threads=1, n=3)
    assert net["step"] == "depth network 32x32 -> 16x16 (onnxruntime, 1 threads)"
    assert match["step"] == "depth match vs K=16 anchors at 16x16"
    assert all(0 < r["p50_ms"] <= r["p99_ms"] for r in (net, match))
