"""View sets (AnchorConf.views, not in the paper): the anchors repeated along tilted optical axes, from the
prior build through the bundle file, the runtime's anchor embedding and filter, to training batches."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import runtime_fixtures as fx  # noqa: E402
from model_data import make_case  # noqa: E402

from gabl_core.cli import main as gabl  # noqa: E402
from gabl_core.errors import AirwayError, BundleError  # noqa: E402
from gabl_core.prior.anchors import AnchorConf, expand_views, view_rotations  # noqa: E402
from gabl_core.prior.build import PriorConf, build_prior  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402

VIEWS = ((12.0, 4), (24.0, 4))   # 1 + 4 + 4 = 9 view sets
TILTS = [0] + [12] * 4 + [24] * 4


def _axis_angles(poses_a: np.ndarray, poses_b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((poses_a[:, :3, 2] * poses_b[:, :3, 2]).sum(1), -1, 1)))


def test_view_rotations_tilt_the_optical_axis_by_the_ring_angle():
    R = view_rotations(VIEWS)
    assert R.shape == (9, 3, 3) and np.allclose(R[0], np.eye(3))
    tilt = np.degrees(np.arccos(R[:, 2, 2]))
    np.testing.assert_allclose(tilt, TILTS, atol=1e-9)
    az = np.degrees(np.arctan2(R[1:, 1, 2], R[1:, 0, 2])) % 360       # where the axis leans, per view
    assert len(set(np.round(az[:4]).tolist())) == 4, "a ring's views lean four different ways"
    assert not set(np.round(az[4:]).tolist()) & set(np.round(az[:4]).tolist()), "the second ring interleaves"
    for bad in (((0.0, 4),), ((90.0, 4),), ((12.0, 0),)):
        with pytest.raises(AirwayError, match="TILTxCOUNT"):
            view_rotations(bad)


def test_build_with_views_keeps_the_paper_anchors_as_set_zero(y_airway, tmp_path):
    mesh, tree = y_airway
    conf = PriorConf(anchors=AnchorConf(num_anchors=10, seed=3), depth_size=(16, 16), progress=False)
    base = build_prior(mesh, conf, tree=tree)
    views = build_prior(mesh, replace(conf, anchors=replace(conf.anchors, views=VIEWS)), tree=tree)
    K = base.num_anchors
    assert views.view_sets == 9 and views.num_anchors == 9 * K and views.anchors_per_view == K
    s0 = views.view_set(0)
    np.testing.assert_array_equal(views.anchor_depths[s0], base.anchor_depths)
    np.testing.assert_array_equal(views.anchor_poses[s0], base.anchor_poses)
    for v in range(9):    # every set is the paper's anchor tree, in its own indices
        np.testing.assert_array_equal(views.anchor_adjacency(view_set=v), base.anchor_adjacency())
    A = views.anchor_adjacency()
    assert A.shape == (9 * K, 9 * K) and A[:K, K:].sum() == 0, "the GCN sees each view set apart"
    for v, tilt in enumerate(TILTS):
        s = views.view_set(v)
        np.testing.assert_allclose(views.anchor_positions[s], base.anchor_positions)
        np.testing.assert_allclose(views.anchor_poses[s][:, :3, 3], base.anchor_poses[:, :3, 3])
        np.testing.assert_allclose(_axis_angles(views.anchor_poses[s], base.anchor_poses), tilt, atol=1e-4)
    assert not np.array_equal(views.anchor_depths[views.view_set(5)], base.anchor_depths), "tilted views see more wall"
    # The filter's graph: every set's tree, plus a zero-length link from each anchor to its other views.
    E = views.filter_edges()
    assert len(E) == 9 * (K - 1) + 8 * K
    links = E[9 * (K - 1):]
    np.testing.assert_array_equal(links[:, 0], np.tile(np.arange(K), 8))          # each centre's look-at anchor
    np.testing.assert_array_equal(links[:, 1], np.arange(K, 9 * K))               # to each of its other views
    assert np.allclose(views.anchor_positions[links[:, 0]], views.anchor_positions[links[:, 1]])
    # The file keeps the view sets; a bundle whose edges do not fit its view sets is refused.
    loaded = PriorBundle.load(views.save(tmp_path / "v.npz"))
    assert loaded.view_sets == 9 and loaded.num_anchors == 9 * K
    with pytest.raises(BundleError, match="view sets"):
        replace(views, view_sets=3)
    np.testing.assert_array_equal(expand_views(base.anchor_poses, base.anchor_edges, ())[0], base.anchor_poses)


def test_prior_cli_views_option(tmp_path, y_airway, capsys):
    from gabl_core.airway.procedural import save_generated

    mesh, tree = y_airway
    folder = save_generated(tmp_path / "y", mesh, tree, {"seed": 0})
    args = ["prior", "build", str(folder), "--out", str(tmp_path / "p.npz"), "--anchors", "8", "--size", "16", "--quiet"]
    assert gabl(args + ["--views", "12x4,24x2"]) == 0
    b = PriorBundle.load(tmp_path / "p.npz")
    assert b.view_sets == 7 and b.num_anchors == 56 and b.source["anchors"]["views"] == [[12.0, 4], [24.0, 2]]
    capsys.readouterr()
    for bad in ("12", "12x", "axb", "95x4", "12x0"):
        assert gabl(args + ["--views", bad, "--overwrite"]) == 2
        err = capsys.readouterr().err
        assert f"'{bad}' is not a ring TILTxCOUNT" in err and "12x4,24x6" in err, err
    assert PriorBundle.load(tmp_path / "p.npz").view_sets == 7, "a refused build leaves the old bundle"
    assert gabl(["prior", "info", str(tmp_path / "p.npz"), "--json"]) == 0
    assert '"view_sets": 7' in capsys.readouterr().out


def _view_bundle(bundle: PriorBundle, views=VIEWS, seed: int = 0) -> PriorBundle:
    """The runtime fixture's bundle with view sets (random depth maps for the tilted views)."""
    poses, edges = expand_views(bundle.anchor_poses, bundle.anchor_edges, views)
    V = len(poses) // bundle.num_anchors
    extra = np.random.default_rng(seed).uniform(5, 50, ((V - 1) * bundle.num_anchors, *bundle.anchor_depths.shape[1:]))
    return replace(bundle, anchor_positions=np.tile(bundle.anchor_positions, (V, 1)), anchor_poses=poses,
                   anchor_roll=np.tile(bundle.anchor_roll, V), anchor_node=np.tile(bundle.anchor_node, V),
                   anchor_edges=edges, anchor_depths=np.concatenate([bundle.anchor_depths, extra.astype(np.float32)]),
                   embeddings={}, view_sets=V)


def test_localizer_embeds_each_view_set_as_its_own_anchor_tree(tmp_path):
    from gabl_core.runtime import Localizer, prepare_image

    model = fx.export_tiny_model(tmp_path / "tiny")
    base = fx.make_bundle()
    views = _view_bundle(base)
    loc = Localizer(model, views)
    K = base.num_anchors
    assert loc.embedding.shape == (9 * K, fx.D)
    for v in (0, 3, 8):
        s = views.view_set(v)
        alone = replace(base, anchor_poses=views.anchor_poses[s], anchor_depths=views.anchor_depths[s], embeddings={})
        np.testing.assert_allclose(loc.embedding[s], Localizer(model, alone).embedding, rtol=1e-5, atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(3):
        out = loc.step(prepare_image(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), fx.INPUT))
        assert 0 <= out.anchor < 9 * K and np.all(np.isfinite(out.T_ct_cam))
    assert loc.anchor_filter.motion.shape == (9 * K, 9 * K)
    # Views of one centre are zero mm apart along the filter's graph: the kernel spreads belief over them alike.
    col = loc.anchor_filter.motion[:, 0].toarray().ravel()
    np.testing.assert_allclose(col[[v * K for v in range(9)]], col[0])


def test_training_batches_draw_view_sets(tmp_path):
    from gabl_core.model.posevec import relative_vector
    from gabl_core.model.presets import get_preset
    from gabl_core.prior.anchors import fine_frames
    from training.data import Case, ClipConf, anchor_labels, make_batch

    path = make_case(tmp_path / "case_0000", seed=0, num_frames=40, num_anchors=12)
    b = PriorBundle.load(path / "prior.npz")
    _view_bundle(b).save(path / "prior.npz")
    model = get_preset("tiny")
    clip = ClipConf(clip_len=8, clips_per_batch=2, view_sets_per_batch=3, label_view_mm=100.0)
    case = Case(path, model, clip)
    batch = make_batch([case], np.random.default_rng(0), model, clip)
    depth, pose, adjacency = batch["anchors"][0]
    assert depth.shape[0] == pose.shape[0] == 36 and adjacency.shape == (36, 36)
    # Nine sets of depth maps are kept in float16 (RAM for hundreds of cases), widened for the network.
    assert case.anchor_depth.dtype == np.float16 and depth.dtype == np.float32
    np.testing.assert_array_equal(adjacency[:12, :12], b.anchor_adjacency())
    assert adjacency[:12, 12:].sum() == 0, "one tree per drawn view set"
    np.testing.assert_array_equal(depth[:12], case.anchor_depth[:12])      # the look-at set is always drawn
    sub = np.flatnonzero((case.anchor_depth[:, None, 0] == depth[None, :, 0]).all((2, 3)).any(1))
    assert len(sub) == 36
    labels = batch["anchor_label"]
    assert batch["anchor_target"].shape == (2, 8, 36) and labels.max() < 36
    # The labels and fine targets are those of the drawn anchors.
    frames = np.array([np.flatnonzero((case.pose_in == p).all(1))[0] for p in batch["pose"][0]])
    np.testing.assert_array_equal(labels[0], anchor_labels(case.poses[frames], case.prior.anchor_poses[sub], 100.0))
    ff = fine_frames(case.prior.anchor_poses, case.prior.canonical_from_ct, model.fine_frame)[sub]
    np.testing.assert_allclose(batch["fine_target"][0], relative_vector(ff[labels[0]], case.poses[frames], model.fine_scale_mm),
                               atol=1e-5)
    # All view sets at once when asked for as many.
    full = make_batch([Case(path, model, replace(clip, view_sets_per_batch=9))], np.random.default_rng(0), model,
                      replace(clip, view_sets_per_batch=9))
    assert full["anchors"][0][0].shape[0] == 108 and full["anchor_target"].shape[-1] == 108


def test_batches_of_one_set_priors_are_those_without_view_sets(tmp_path):
    """A prior without view sets draws no random numbers for them: its batches are the same, bit for bit, for
    any --view-sets-per-batch, and are the clips a reconstruction without view sets draws."""
    from gabl_core.model.presets import get_preset
    from training.data import Case, ClipConf, anchor_labels, make_batch, sample_indices

    root = tmp_path / "data"
    for i in range(3):
        make_case(root / f"case_{i:04d}", seed=i, num_frames=40, num_anchors=12)
    model = get_preset("tiny")
    clip = ClipConf(clip_len=8, clips_per_batch=2, cases_per_batch=2, label_view_mm=100.0)
    batches = []
    for v in (1, 2, 3):
        c = replace(clip, view_sets_per_batch=v)
        cases = [Case(p, model, c) for p in sorted(root.iterdir())]
        rng = np.random.default_rng(7)
        batches.append((make_batch(cases, rng, model, c), rng.random()))
    (ref, after), others = batches[0], batches[1:]
    for b, a in others:
        assert a == after, "the same random numbers were drawn"
        for k, x in ref.items():
            if k != "anchors":
                np.testing.assert_array_equal(b[k], x, err_msg=k)
        for (d0, p0, a0), (d1, p1, a1) in zip(ref["anchors"], b["anchors"]):
            np.testing.assert_array_equal(d0, d1), np.testing.assert_array_equal(p0, p1)
            np.testing.assert_array_equal(a0, a1)
    # The reconstruction: cases, then one clip per slot; the anchors are each prior's, whole.
    rng = np.random.default_rng(7)
    chosen = rng.choice(3, size=2, replace=False)
    np.testing.assert_array_equal(ref["case_index"], chosen)
    for slot, i in enumerate(chosen):
        case = cases[i]
        idx = sample_indices(rng, len(case), clip)
        np.testing.assert_array_equal(ref["pose"][slot], case.pose_in[idx])
        np.testing.assert_array_equal(ref["anchor_label"][slot],
                                      anchor_labels(case.poses[idx], case.prior.anchor_poses, 100.0))
        depth, pose, adjacency = ref["anchors"][slot]
        assert depth.dtype == np.float32 and depth.shape[0] == case.prior.num_anchors == 12
        np.testing.assert_array_equal(depth[:, 0], case.prior.anchor_depths)
        np.testing.assert_array_equal(adjacency, case.prior.anchor_adjacency())
