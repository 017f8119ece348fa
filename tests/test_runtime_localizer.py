"""The onnxruntime Localizer end to end on a contract-shaped ONNX pair (tests/runtime_fixtures.py)."""
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import runtime_fixtures as fx  # noqa: E402

from gabl_core.errors import BundleError, ModelError  # noqa: E402
from gabl_core.geometry import make_pose, matrix_from_rot6d, rotation_from_offset6d  # noqa: E402
from gabl_core.runtime import AnchorFilterConfig, CovarianceConfig, FusionConfig, Localizer, PhotometricConfig, prepare_image  # noqa: E402
from gabl_core.runtime.preprocess import ImageError  # noqa: E402

HEADS_ONLY = CovarianceConfig(spread=False, translation_scale=1.0, rotation_scale=1.0)   # the heads' variances


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return fx.export_tiny_model(tmp_path_factory.mktemp("model") / "tiny")


# The detected rotation from the model's fine offset (the photometric match's roll replaces it by default).
FINE_ROT = PhotometricConfig(roll=False)


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [prepare_image(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), fx.INPUT) for _ in range(n)]


def test_fine_offsets_are_relative_to_the_reference_frames(tmp_path):
    """A model exported with fine_frame 'reference' decodes T_detect = reference_poses[k] @ fine;
    an unknown value is a clear model error."""
    from gabl_core.prior.anchors import reference_poses
    bundle = fx.make_bundle()
    loc = Localizer(fx.export_tiny_model(tmp_path / "ref", fine_frame="reference"), bundle, photometric=FINE_ROT)
    fine = make_pose(rotation_from_offset6d(fx.FINE_VEC[3:]), fx.FINE_VEC[:3] * 10.0)
    ref = reference_poses(bundle.anchor_poses, bundle.canonical_from_ct)
    for rgb in frames(3):
        out = loc.step(rgb)
        assert np.allclose(out.T_detect, ref[out.anchor] @ fine)
    with pytest.raises(ModelError, match="fine_frame"):
        Localizer(fx.export_tiny_model(tmp_path / "bad", fine_frame="camera"), bundle)


def test_decode_follows_the_contract(model_dir):
    bundle = fx.make_bundle()
    # always agree -> detect; the heads' variances alone (the spread and the scale: their own test)
    loc = Localizer(model_dir, bundle, fusion=FusionConfig(base_mm=100.0), photometric=FINE_ROT, covariance=HEADS_ONLY)
    assert loc.input_size == (fx.INPUT, fx.INPUT) and loc.intrinsics.width == fx.INPUT
    fine = make_pose(rotation_from_offset6d(fx.FINE_VEC[3:]), fx.FINE_VEC[:3] * 10.0)
    # the fixture's shrunken columns: Gram-Schmidt would decode another rotation
    assert not np.allclose(fine[:3, :3], matrix_from_rot6d(fx.FINE_VEC[3:].astype(float)), atol=1e-3)
    track = make_pose(np.eye(3), fx.TRACK_VEC[:3] * 1.0)
    prev = None
    for i, rgb in enumerate(frames(5)):
        out = loc.step(rgb)
        assert out.position == i and out.mode == "detect" and out.threshold_mm == 100.0
        assert np.allclose(out.T_detect, bundle.anchor_poses[out.anchor] @ fine)
        assert np.allclose(out.T_track, out.T_detect if prev is None else prev @ track)
        assert np.allclose(out.T_ct_cam, out.T_detect)
        assert out.branch == int(bundle.tree.nearest_branch(out.T_ct_cam[:3, 3])[0])
        assert out.branch_name in {"trachea", "right main bronchus", "left main bronchus"}
        # fine_logvar -2 at 10 mm per unit, one log variance over 7 per-axis variances:
        # exp(-2) / 7 * 100 mm^2, exp(-2) / 7 rad^2
        assert np.allclose(np.diag(out.covariance), [np.exp(-2) / 7 * 100] * 3 + [np.exp(-2) / 7] * 3)
        prev = out.T_ct_cam


def test_tracking_composes_offsets_and_adds_variance(model_dir):
    loc = Localizer(model_dir, fx.make_bundle(), fusion=FusionConfig(base_mm=0.0, slope_mm=0.0),  # always track
                    covariance=HEADS_ONLY)
    first = loc.step(frames(1)[0])
    assert first.mode == "detect"
    cov = first.covariance
    for i, rgb in enumerate(frames(3, seed=1), start=1):
        out = loc.step(rgb)
        assert out.mode == "track"
        assert np.allclose(out.T_ct_cam[:3, 3], first.T_ct_cam[:3, 3] + first.T_ct_cam[:3, 2] * 0.5 * i)
        cov = cov + np.diag([np.exp(-4) / 7] * 6)
        assert np.allclose(out.covariance, cov)


def test_constant_cost_state_beyond_window_and_reset(model_dir):
    bundle = fx.make_bundle()
    loc = Localizer(model_dir, bundle)
    seq = frames(3 * fx.WIN + 2)
    shapes, outs = set(), []
    for rgb in seq:
        outs.append(loc.step(rgb))
        shapes.add((loc.past_key.shape, loc.past_value.shape))
    assert shapes == {((fx.L, fx.HKV, fx.WIN, fx.DH),) * 2}
    assert outs[-1].position == len(seq) - 1 and loc.position == len(seq)
    key_before = loc.past_key.copy()
    loc.reset()
    assert loc.position == 0 and not loc.past_key.any() and key_before.any()
    again = [loc.step(rgb) for rgb in seq[:5]]
    for a, b in zip(outs[:5], again):
        assert a.mode == b.mode and a.anchor == b.anchor and np.allclose(a.T_ct_cam, b.T_ct_cam)


def test_anchor_embeddings_are_cached_per_model_hash(model_dir):
    bundle = fx.make_bundle()
    assert not bundle.embeddings
    loc = Localizer(model_dir, bundle)
    assert set(bundle.embeddings) == {"tiny0000"} and bundle.embeddings["tiny0000"].shape == (12, fx.D)
    bundle.embeddings["tiny0000"] = bundle.embeddings["tiny0000"] + 1.0   # a cached value is used as is
    assert np.allclose(Localizer(model_dir, bundle).embedding, loc.embedding + 1.0)


def test_non_finite_outputs_are_a_model_error_and_lose_only_that_frame(tmp_path):
    bad = np.full(9, np.nan, np.float32)
    loc = Localizer(fx.export_tiny_model(tmp_path / "nan", fine_vec=bad), fx.make_bundle())
    with pytest.raises(ModelError, match="non-finite fine_pose"):
        loc.step(frames(1)[0])
    assert loc.position == 0 and loc.T_prev is None    # the state did not move on


def test_a_frame_that_fails_after_the_model_leaves_the_state_as_it_was(model_dir):
    """The cache, position and previous pose move on together, after the whole frame is decoded: a
    failure past the model (here the fusion) loses that frame alone, and the next frame continues as if it
    had never come."""
    rgbs = frames(3)
    ref = Localizer(model_dir, fx.make_bundle())
    want = [ref.step(r).T_ct_cam for r in (rgbs[0], rgbs[2])]
    loc = Localizer(model_dir, fx.make_bundle())
    loc.step(rgbs[0])
    update = loc.fusion.update
    loc.fusion.update = lambda *a: (_ for _ in ()).throw(np.linalg.LinAlgError("SVD did not converge"))
    with pytest.raises(np.linalg.LinAlgError):
        loc.step(rgbs[1])
    assert loc.position == 1
    loc.fusion.update = update
    np.testing.assert_allclose(loc.step(rgbs[2]).T_ct_cam, want[1], atol=1e-5)
    out = loc.step(rgbs[0])
    out.T_ct_cam[:3, 3] *= 1e-3        # a caller converting to metres in place ...
    assert np.abs(loc.T_prev[:3, 3]).max() > np.abs(out.T_ct_cam[:3, 3]).max()   # ... leaves the state alone


def test_wrong_frame_size_is_refused(model_dir):
    loc = Localizer(model_dir, fx.make_bundle())
    with pytest.raises(ImageError, match="prepare_image"):
        loc.step(np.zeros((fx.INPUT + 1, fx.INPUT, 3), np.uint8))


def test_mismatched_bundle_is_a_bundle_error(model_dir):
    with pytest.raises(BundleError, match="gabl prior build"):
        Localizer(model_dir, fx.make_bundle(depth=fx.DEPTH * 2))


def test_missing_or_corrupt_model_is_a_model_error(model_dir, tmp_path):
    with pytest.raises(ModelError, match="does not exist.*gabl export"):
        Localizer(tmp_path / "nope", fx.make_bundle())
    broken = tmp_path / "broken"
    shutil.copytree(model_dir, broken)
    (broken / "frame_step.onnx").write_bytes(b"not an onnx file")
    with pytest.raises(ModelError, match="not a loadable ONNX graph"):
        Localizer(broken, fx.make_bundle())
    (broken / "frame_step.onnx").unlink()
    with pytest.raises(ModelError, match="frame_step.onnx does not exist"):
        Localizer(broken, fx.make_bundle())


def test_graphs_of_different_exports_are_refused(model_dir, tmp_path):
    other = fx.export_tiny_model(tmp_path / "other", model_hash="other000")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(model_dir / "anchor_encoder.onnx", mixed)
    shutil.copy(other / "frame_step.onnx", mixed)
    with pytest.raises(ModelError, match="different exports"):
        Localizer(mixed, fx.make_bundle())


# --- the real model: an untrained `tiny` export by training/export.py -----------------------------
@pytest.fixture(scope="module")
def real_export(tmp_path_factory):
    torch = pytest.importorskip("torch")
    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import get_preset
    from training.export import export_model
    torch.manual_seed(0)
    return export_model(GABL(get_preset("tiny")), tmp_path_factory.mktemp("real") / "tiny")


def test_real_export_streams_with_constant_state_and_resets(real_export):
    from gabl_core.runtime.onnx_model import load_model
    info = load_model(real_export)[2]
    bundle = fx.make_bundle(num_anchors=20, depth=info.depth_size[0])
    loc = Localizer(real_export, bundle)
    assert loc.input_size == info.input_size and info.model_hash in bundle.embeddings
    seq = frames(2 * info.window + 5)
    seq = [prepare_image(np.repeat(np.repeat(f, 2, 0), 2, 1), loc.input_size) for f in seq]
    outs = []
    for rgb in seq:
        outs.append(loc.step(rgb))
        assert loc.past_key.shape == info.kv_shape and loc.past_value.shape == info.kv_shape
    assert outs[-1].position == len(seq) - 1
    for o in outs:
        R = o.T_ct_cam[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
        assert 0 <= o.anchor < 20 and np.all(np.isfinite(o.covariance)) and np.all(np.diag(o.covariance) > 0)
    loc.reset()
    again = [loc.step(rgb) for rgb in seq[:info.window + 2]]
    for a, b in zip(outs, again):
        assert a.anchor == b.anchor and a.mode == b.mode and np.allclose(a.T_ct_cam, b.T_ct_cam, atol=1e-5)


def test_real_export_refuses_a_bundle_of_another_depth_size(real_export):
    with pytest.raises(BundleError, match="rebuild the prior"):
        Localizer(real_export, fx.make_bundle(depth=fx.DEPTH + 8))


def test_bench_dir_times_an_export(model_dir):
    from training.bench_model import BenchConf, bench_dir
    row = bench_dir(model_dir, "fixture", 5, BenchConf(warmup=1, anchors=12, anchor_runs=1))
    assert row["frames"] == 5 and 0 < row["step_p50_ms"] <= row["step_p99_ms"] and row["anchor_encoder_ms"] > 0


def test_anchor_filter_smooths_the_models_argmax_and_can_be_switched_off(model_dir):
    """The filter picks the anchor (StepResult.anchor), the model's own argmax is kept beside it
    (anchor_model, T_detect_model); both decode with the same fine offset. Off: the paper's argmax."""
    bundle = fx.make_bundle()
    fine = make_pose(rotation_from_offset6d(fx.FINE_VEC[3:]), fx.FINE_VEC[:3] * 10.0)
    # the tiny model's argmax: anchor 6 for a grey frame, 3 (14 mm away along the tree) for a black one
    grey = np.full((fx.INPUT, fx.INPUT, 3), 128, np.uint8)
    seq = [grey] * 10 + [np.zeros_like(grey)] + [grey] * 3
    on = Localizer(model_dir, bundle, fusion=FusionConfig(base_mm=1e3), photometric=FINE_ROT)
    off = Localizer(model_dir, bundle, fusion=FusionConfig(base_mm=1e3),
                    anchor_filter=AnchorFilterConfig(enabled=False), photometric=FINE_ROT)
    a_on, a_off = [on.step(f) for f in seq], [off.step(f) for f in seq]
    assert all(a.anchor == a.anchor_model and np.allclose(a.T_detect, a.T_detect_model) for a in a_off)
    assert [a.anchor_model for a in a_on] == [a.anchor for a in a_off]      # the model is the same
    for a in a_on:
        assert np.allclose(a.T_detect, bundle.anchor_poses[a.anchor] @ fine)
        assert np.allclose(a.T_detect_model, bundle.anchor_poses[a.anchor_model] @ fine)
    assert a_on[0].anchor == a_on[0].anchor_model                           # no belief yet: the argmax
    assert [a.anchor for a in a_off] == [6] * 10 + [3] + [6] * 3             # a one-frame hop...
    assert [a.anchor for a in a_on] == [6] * 14                              # ...the filter does not take
    on.reset()
    assert on.anchor_filter.belief is None


def test_the_photometric_score_moves_the_anchor_and_can_be_switched_off(model_dir):
    """The match's NCC, weighted, is added to the model's logits before the anchor is picked (filter off:
    their argmax); weight 0 is the model alone. The model's own argmax stays beside it."""
    from gabl_core.runtime import AnchorFilterConfig, PhotometricMatch
    bundle = fx.make_bundle()
    off = AnchorFilterConfig(enabled=False)
    heavy = Localizer(model_dir, bundle, anchor_filter=off, photometric=PhotometricConfig(weight=100.0))
    alone = Localizer(model_dir, bundle, anchor_filter=off, photometric=PhotometricConfig(weight=0.0))
    assert alone.photometric is None
    match = PhotometricMatch(bundle.anchor_depths, bundle.intrinsics)
    moved = 0
    for rgb in frames(6, seed=4):
        h, a = heavy.step(rgb), alone.step(rgb)
        assert a.anchor == a.anchor_model == h.anchor_model                  # the model is the same
        assert h.anchor == int(match.scores(rgb, heavy.intrinsics)[0].argmax())
        moved += h.anchor != a.anchor
    assert moved >= 1


def test_the_photometric_roll_turns_the_selected_anchor(model_dir):
    """PhotometricConfig.roll (the default): the detected rotation is the selected anchor's turned about its
    optical axis by the match's roll for it; the detected position is the fine offset's, as without it."""
    from scipy.spatial.transform import Rotation

    from gabl_core.runtime import PhotometricMatch
    bundle = fx.make_bundle()
    rolled = Localizer(model_dir, bundle)
    plain = Localizer(model_dir, bundle, photometric=PhotometricConfig(roll=False))
    assert rolled.photometric.conf.roll
    match = PhotometricMatch(bundle.anchor_depths, bundle.intrinsics)
    for rgb in frames(4, seed=5):
        r, p = rolled.step(rgb), plain.step(rgb)
        assert r.anchor == p.anchor and np.allclose(r.T_detect[:3, 3], p.T_detect[:3, 3])
        turn = Rotation.from_rotvec([0, 0, match.scores(rgb, rolled.intrinsics)[1][r.anchor]]).as_matrix()
        assert np.allclose(r.T_detect[:3, :3], bundle.anchor_poses[r.anchor, :3, :3] @ turn)
        assert np.allclose(r.T_detect_model, p.T_detect_model)                 # the paper's detection: the model's
    grey = np.full((fx.INPUT, fx.INPUT, 3), 128, np.uint8)                       # no shading: no roll, the model's
    assert np.allclose(rolled.step(grey).T_detect, plain.step(grey).T_detect)


def test_the_published_covariance_adds_the_belief_spread_and_one_scale(model_dir):
    """CovarianceConfig (defaults: spread on, translation x 2, rotation x 1.414): a detected frame's translation
    covariance is (the fine head's + the anchor belief's spread about the detected position) x 2; a tracked
    frame's is (the previous one's + the tracker's) x 2, the spread not added again; the rotation block is
    the heads' x 1.414. Positive definite and symmetric throughout; the poses are the same."""
    bundle = fx.make_bundle()
    assert CovarianceConfig() == CovarianceConfig(spread=True, translation_scale=2.0, rotation_scale=1.414)
    fusion = FusionConfig(base_mm=0.0, slope_mm=0.0)          # detect the first frame, track the rest
    plain = Localizer(model_dir, bundle, fusion=fusion, covariance=HEADS_ONLY)
    shipped = Localizer(model_dir, bundle, fusion=fusion)
    S0 = None
    for i, rgb in enumerate(frames(4, seed=7)):
        p, s = plain.step(rgb), shipped.step(rgb)
        assert np.allclose(p.T_ct_cam, s.T_ct_cam) and p.mode == s.mode == ("detect" if i == 0 else "track")
        if i == 0:
            S0 = shipped.anchor_filter.spread(bundle.anchor_positions, s.T_detect[:3, 3])
            assert np.trace(S0) > 0
        assert np.allclose(s.covariance[:3, :3], 2.0 * (p.covariance[:3, :3] + S0))
        assert np.allclose(s.covariance[3:, 3:], 1.414 * p.covariance[3:, 3:]) and not s.covariance[:3, 3:].any()
        assert np.array_equal(s.covariance, s.covariance.T) and np.linalg.eigvalsh(s.covariance).min() > 0
    for bad in ("translation_scale", "rotation_scale"):
        with pytest.raises(ValueError, match=bad):
            CovarianceConfig(**{bad: 0.0})


def test_the_roll_filter_turns_the_anchor_by_the_filtered_roll(model_dir):
    """RollFilterConfig(enabled=True): the detected rotation is the selected anchor's turned by the roll
    filter's roll, fed with the match's curve of that anchor; reset() forgets it, and a frame that fails
    after the model leaves its belief as it was. Off by default."""
    from scipy.spatial.transform import Rotation

    from gabl_core.runtime import PhotometricMatch, RollFilter, RollFilterConfig
    bundle = fx.make_bundle()
    assert Localizer(model_dir, bundle).roll_filter is None
    conf = RollFilterConfig(enabled=True, sharpness=2.0)
    loc = Localizer(model_dir, bundle, roll_filter=conf)
    match, ref = PhotometricMatch(bundle.anchor_depths, bundle.intrinsics), RollFilter(loc.photometric.conf.angles, conf)
    rgbs = frames(5, seed=6)
    for i, rgb in enumerate(rgbs[:4]):
        if i == 2:   # fails in the fusion: lost whole, the roll filter's belief included
            update = loc.fusion.update
            loc.fusion.update = lambda *a: (_ for _ in ()).throw(np.linalg.LinAlgError("SVD did not converge"))
            with pytest.raises(np.linalg.LinAlgError):
                loc.step(rgb)
            loc.fusion.update = update
            continue
        r = loc.step(rgb)
        Q, corr = match.correlate(rgb, loc.intrinsics)
        R_k = bundle.anchor_poses[r.anchor, :3, :3]
        want = R_k @ Rotation.from_rotvec([0, 0, ref.update(corr[r.anchor], R_k, Q)]).as_matrix()
        assert np.allclose(r.T_detect[:3, :3], want, atol=1e-6)
    loc.reset()
    assert loc.roll_filter.belief is None


def test_two_log_variance_export_gives_translation_and_rotation_variances(tmp_path):
    """An export with logvar_parts 2 outputs fine_logvar [2]; the covariance takes translation and rotation
    variances apart (fine scale 10 mm: exp(s_t) / 3 * 100 mm^2, exp(s_r) / 4 rad^2 per axis)."""
    torch = pytest.importorskip("torch")
    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import get_preset
    from training.export import export_model
    torch.manual_seed(0)
    model = GABL(get_preset("tiny", logvar_parts=2))
    with torch.no_grad():
        model.regressor.mlp[-1].bias[9:] = torch.tensor([-1.0, 0.5])
    out = export_model(model, tmp_path / "lv2")
    from gabl_core.runtime.onnx_model import load_model
    info = load_model(out)[2]
    loc = Localizer(out, fx.make_bundle(num_anchors=20, depth=info.depth_size[0]),
                    covariance=HEADS_ONLY)
    first = loc.step(prepare_image(np.zeros((*loc.input_size, 3), np.uint8), loc.input_size))
    assert first.mode == "detect"
    assert np.allclose(np.diag(first.covariance), [np.exp(-1.0) / 3 * 100] * 3 + [np.exp(0.5) / 4] * 3, rtol=1e-5)


def test_a_log_variance_count_off_the_contract_is_a_model_error():
    from gabl_core.runtime.covariance import covariance_from_logvar
    with pytest.raises(ModelError, match="1 or 2"):
        covariance_from_logvar(np.zeros(3, np.float32), 10.0)
