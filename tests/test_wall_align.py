"""The wall alignment (gabl_core/runtime/wall_align.py): the frame's depth fitted to the airway's wall, the
rule that keeps or replaces the tracked pose, the prior's surface and `gabl prior add-surface`."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gabl_core.errors import BundleError, GablError
from gabl_core.prior.bundle import PriorBundle
from gabl_core.runtime.wall_align import WallAlign, WallAlignConfig, WallTracker


def _wall(y_prior, **conf):
    """The Y airway's surface as `gabl prior build` samples it (its tubes' triangles are 60 mm long: their
    vertices alone would leave the wall between them empty)."""
    from gabl_core.prior.build import surface_samples
    mesh, bundle = y_prior
    return WallAlign(*surface_samples(mesh), bundle.intrinsics, WallAlignConfig(**conf))


def _moved(T, shift_cam_mm, tilt_deg, axis=(1.0, 0.0, 0.0)):
    """T moved by shift_cam_mm (in its own camera frame) and turned by tilt_deg about a camera axis."""
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(np.radians(tilt_deg) * np.asarray(axis)).as_matrix()
    M[:3, 3] = shift_cam_mm
    return T @ M


def _anchor_near(bundle, z_mm):
    """The index of the anchor whose camera centre is nearest the trachea point at height z_mm."""
    return int(np.argmin(np.linalg.norm(bundle.anchor_positions - [0.0, 0.0, z_mm], axis=1)))


def test_exact_depth_brings_a_moved_pose_back_to_the_wall(y_prior):
    """An anchor's own rendered depth, its pose moved 1.5 mm sideways and tilted 4 deg: the fit returns to
    within 0.1 mm across the trachea and 0.3 deg of it, and within 0.5 mm along it (only the carina ahead fixes
    that), the residual near 0; the true pose is a fixed point."""
    _, bundle = y_prior
    wall = _wall(y_prior)
    k = _anchor_near(bundle, 55.0)   # in the trachea, the carina ahead
    T_true, pts = bundle.anchor_poses[k], wall.points(bundle.anchor_depths[k])
    assert len(pts) > 300
    T0 = _moved(T_true, [1.5, -0.8, 0.0], 4.0)
    T, rms = wall.align(T0, pts)
    err = T[:3, 3] - T_true[:3, 3]   # the trachea runs along z
    assert np.linalg.norm(err[:2]) < 0.1 and abs(err[2]) < 0.5
    assert np.degrees(np.arccos(min(1.0, T[:3, 2] @ T_true[:3, 2]))) < 0.3   # the optical axis (the roll is free)
    assert rms < 0.2
    T_fix, rms_fix = wall.align(T_true, pts)
    assert np.linalg.norm(T_fix[:3, 3] - T_true[:3, 3]) < 0.1 and rms_fix < 0.2


def _in_bronchus(bundle):
    """An anchor's pose in the right main bronchus (5.5 mm radius against the trachea's 8)."""
    return bundle.anchor_poses[int(np.argmin(np.linalg.norm(bundle.anchor_positions - [-15.0, 0.0, 26.0], axis=1)))]


def test_the_fit_of_the_right_pose_beats_a_wrong_one(y_prior):
    """The trachea's depth fitted from its pose and from a pose in a main bronchus (a narrower tube): the true
    one's residual is lower, which is what the tracker's rule compares. (From 6 mm along the trachea the fit
    slides back to the true pose: the carina ahead fixes it.)"""
    _, bundle = y_prior
    wall = _wall(y_prior)
    k = _anchor_near(bundle, 55.0)
    pts = wall.points(bundle.anchor_depths[k])
    _, rms_true = wall.align(bundle.anchor_poses[k], pts)
    T_slid, rms_slid = wall.align(_moved(bundle.anchor_poses[k], [0.0, 0.0, 6.0], 0.0), pts)
    assert np.linalg.norm(T_slid[:3, 3] - bundle.anchor_poses[k][:3, 3]) < 0.5 and rms_slid < rms_true + 0.15
    _, rms_wrong = wall.align(_in_bronchus(bundle), pts)
    assert rms_true < 0.2 and rms_wrong > rms_true + 0.5


def test_too_few_points_leave_the_pose_and_say_so(y_prior):
    _, bundle = y_prior
    wall = _wall(y_prior, max_depth_mm=0.5)   # nothing that near
    T0 = bundle.anchor_poses[0]
    pts = wall.points(bundle.anchor_depths[0])
    T, rms = wall.align(T0, pts)
    assert len(pts) < 20 and np.isinf(rms) and np.array_equal(T, T0)
    tracker = WallTracker(wall)
    T_out, rms_out, which = tracker.update(T0, bundle.anchor_depths[0])
    assert which == "off" and np.isnan(rms_out) and np.array_equal(T_out, T0) and tracker.previous is None


def test_no_hit_and_bad_depth_are_left_out(y_prior):
    _, bundle = y_prior
    wall = _wall(y_prior)
    d = bundle.anchor_depths[0].astype(np.float64)
    n = len(wall.points(d))
    d[:8] = np.nan
    d[8:16] = 0.0
    d[16:24] = np.inf
    assert 0 < len(wall.points(d)) < n and np.all(np.isfinite(wall.points(d)))


def test_the_tracker_keeps_its_lock_unless_the_redetection_fits_better_by_the_margin(y_prior):
    """First frame: the re-detection, aligned. Then a re-detection in a main bronchus (a worse fit) is refused
    and the previous pose is tracked; one that fits as well is refused with a margin; a lock in the bronchus
    is left for a re-detection that fits better, even without a margin."""
    _, bundle = y_prior
    k = _anchor_near(bundle, 55.0)
    T_true, depth = bundle.anchor_poses[k], bundle.anchor_depths[k]
    tracker = WallTracker(_wall(y_prior, switch_margin_mm=0.3))
    T, rms, which = tracker.update(_moved(T_true, [1.0, 0.0, 0.0], 2.0), depth)
    assert which == "detect" and np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.1
    T, rms, which = tracker.update(_in_bronchus(bundle), depth)
    assert which == "previous" and np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.1
    fitted = WallTracker(_wall(y_prior, switch_margin_mm=0.3, redetect_beyond_mm=0.0))   # fit every re-detection
    fitted.update(T_true, depth)
    T, _, which = fitted.update(_moved(T_true, [0.3, 0.0, 0.0], 0.0), depth)
    assert which == "previous"
    free = WallTracker(_wall(y_prior, switch_margin_mm=0.0))
    free.update(_in_bronchus(bundle), depth)   # locked in the wrong tube
    T, _, which = free.update(T_true, depth)
    assert which == "detect" and np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.1
    tracker.reset()
    assert tracker.previous is None


def test_predict_motion_moves_the_lock_along_a_tube_the_wall_leaves_free(y_prior):
    """Mid-trachea, the depth cut at 25 mm (only the tube's wall is seen, not the carina): the scope moves 2 mm
    ahead while the re-detection stays where it was. Fitted from the previous output the lock stays ~2 mm
    behind (the wall cannot tell); moved first by the tracker's offset it follows to within 0.1 mm."""
    from gabl_core.prior.build import render_depths
    mesh, bundle = y_prior
    T_a = bundle.anchor_poses[_anchor_near(bundle, 88.0)]
    T_b = _moved(T_a, [0.0, 0.0, 2.0], 0.0)
    d_a, d_b = render_depths(mesh, np.stack([T_a, T_b]), bundle.intrinsics, progress=False)
    err = {}
    for predict in (False, True):
        tracker = WallTracker(_wall(y_prior, max_depth_mm=25.0, predict_motion=predict))
        tracker.update(T_a, d_a)
        T, _, which = tracker.update(T_a, d_b, np.linalg.solve(T_a, T_b))
        assert which == "previous"
        err[predict] = np.linalg.norm(T[:3, 3] - T_b[:3, 3])
    assert err[False] > 1.5 and err[True] < 0.1, err
    # No previous output (the first frame) or predict_motion off: the offset changes nothing.
    M = np.linalg.solve(T_a, T_b)
    for conf, seq in (({"predict_motion": True}, [(T_a, d_a)]), ({}, [(T_a, d_a), (T_a, d_b), (T_b, d_b)])):
        given, plain = WallTracker(_wall(y_prior, **conf)), WallTracker(_wall(y_prior, **conf))
        for T, d in seq:
            assert np.array_equal(given.update(T, d, M)[0], plain.update(T, d)[0])


def test_axis_gain_moves_a_kept_lock_along_its_tube_toward_the_redetections_only(y_prior):
    """Mid-trachea, the depth cut at 25 mm (the tube's wall only): the lock starts 4 mm behind the camera and the
    re-detections are right. The wall keeps the lock where it is; with axis_gain 0.1 it closes about a tenth of the
    gap a frame. A re-detection off the lock's optical axis by axis_lateral_mm or more (another tube) moves
    nothing; within it, only the offset along the axis counts."""
    from gabl_core.prior.build import render_depths
    mesh, bundle = y_prior
    T_a = bundle.anchor_poses[_anchor_near(bundle, 88.0)]
    T_b = _moved(T_a, [0.0, 0.0, 4.0], 0.0)
    d_b = render_depths(mesh, T_b[None], bundle.intrinsics, progress=False)[0]
    err = {}
    for gain in (0.0, 0.1):
        tracker = WallTracker(_wall(y_prior, max_depth_mm=25.0, axis_gain=gain))
        tracker.update(T_a, d_b)   # the first frame: locked 4 mm behind
        err[gain] = []
        for _ in range(10):
            T, _, which = tracker.update(T_b, d_b)
            assert which == "previous"
            err[gain].append(np.linalg.norm(T[:3, 3] - T_b[:3, 3]))
    assert min(err[0.0]) > 3.5, err
    assert abs(err[0.1][0] - 3.6) < 0.1 and np.all(np.diff(err[0.1]) < 0) and err[0.1][-1] < 2.0, err
    tracker = WallTracker(_wall(y_prior, axis_gain=0.1))
    for lateral, moved in ((6.0, 0.0), (4.0, 1.0)):
        T = tracker._along_axis(T_a, _moved(T_a, [lateral, 0.0, 10.0], 0.0))
        assert np.allclose(T[:3, 3], _moved(T_a, [0.0, 0.0, moved], 0.0)[:3, 3]) and np.allclose(T[:3, :3], T_a[:3, :3])


def _fair_fit_run(y_prior, **conf):
    """One step per fit: locked first in the right main bronchus on the trachea's depth (a poor fit that creeps
    toward the trachea), then one re-detection 4 mm and 10 deg off the true pose, then bronchus re-detections
    again -> [(which, error mm)] per frame."""
    mesh, bundle = y_prior
    k = _anchor_near(bundle, 55.0)
    T_true, depth = bundle.anchor_poses[k], bundle.anchor_depths[k]
    tracker = WallTracker(_wall(y_prior, iterations=1, **conf))
    seq = [_in_bronchus(bundle), _moved(T_true, [4.0, 0.0, 0.0], 10.0)] + [_in_bronchus(bundle)] * 8
    return [(w, float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))) for T, _, w in
            (tracker.update(T, depth) for T in seq)]


def test_a_challenger_fitted_over_frames_takes_over_a_poor_lock(y_prior):
    """Fitted once, the good re-detection does not beat the lock by the margin and is lost (the output keeps
    the poor lock); kept as a challenger and fitted again the next frame it does, and the output is then within
    0.2 mm of the truth; with more steps for the re-detection's own fit it takes over at once."""
    plain = _fair_fit_run(y_prior)
    assert [w for w, _ in plain] == ["detect"] + ["previous"] * 9 and plain[-1][1] > 10
    kept = _fair_fit_run(y_prior, challenger=True)
    assert [w for w, _ in kept[:3]] == ["detect", "previous", "detect"] and kept[-1][1] < 0.2
    more = _fair_fit_run(y_prior, redetect_iterations=20)
    assert more[1][0] == "detect" and more[-1][1] < 0.2


def test_the_challenger_is_state_an_off_frame_keeps_and_a_switch_drops(y_prior):
    """After a refused re-detection the challenger is held (in `state`); a frame with no depth leaves it as it
    was; the frame it wins, it becomes the output and is dropped; a lock the re-detection agrees with holds none."""
    mesh, bundle = y_prior
    k = _anchor_near(bundle, 55.0)
    T_true, depth = bundle.anchor_poses[k], bundle.anchor_depths[k]
    tracker = WallTracker(_wall(y_prior, iterations=1, challenger=True))
    tracker.update(_in_bronchus(bundle), depth)
    assert tracker.update(_moved(T_true, [4.0, 0.0, 0.0], 10.0), depth)[2] == "previous"
    held = tracker.challenger
    assert held is not None and tracker.state()[3] is held
    assert tracker.update(_in_bronchus(bundle), np.full_like(depth, np.nan))[2] == "off"
    assert tracker.challenger is held
    T, _, which = tracker.update(_in_bronchus(bundle), depth)
    assert which == "detect" and tracker.challenger is None and np.array_equal(tracker.previous, T)
    tracker.update(T_true, depth)   # near the lock: not fitted on its own, no challenger
    assert tracker.challenger is None


def test_evidence_frames_needs_a_challenger_to_keep_fitting_better_to_take_the_lock(y_prior):
    """Locked at the trachea's true pose; then the video shows the right main bronchus, and the re-detection is
    there. By one frame's residual the re-detection takes over at once; judged over about 10 frames it is kept as
    the challenger (in `state`, across an off frame) and takes over only after frames of fitting better, at the
    bronchus's pose; a frame it loses resets nothing it has not earned (a new place must beat it by the margin)."""
    _, bundle = y_prior
    k = _anchor_near(bundle, 55.0)
    j = int(np.argmin(np.linalg.norm(bundle.anchor_positions - [-15.0, 0.0, 26.0], axis=1)))
    T_true, d_true, T_br, d_br = bundle.anchor_poses[k], bundle.anchor_depths[k], bundle.anchor_poses[j], bundle.anchor_depths[j]
    plain = WallTracker(_wall(y_prior, switch_margin_mm=0.1))
    plain.update(T_true, d_true)
    assert plain.update(T_br, d_br)[2] == "detect"
    # (the lock slides to fit the bronchus's depth at 0.41 mm RMS against the challenger's ~0.1: a margin of 0.1)
    tracker = WallTracker(_wall(y_prior, evidence_frames=10, switch_margin_mm=0.1))
    assert tracker.update(T_true, d_true)[2] == "detect" and np.isfinite(tracker.evidence[0])
    seq = [tracker.update(T_br, d_br)]
    assert seq[0][2] == "previous" and tracker.challenger is not None and tracker.state()[4] == tracker.evidence
    held = tracker.state()
    assert tracker.update(T_br, np.full_like(d_br, np.nan))[2] == "off" and tracker.state() == held
    while seq[-1][2] == "previous" and len(seq) < 60:
        seq.append(tracker.update(T_br, d_br))
    assert 5 <= len(seq) < 60 and seq[-1][2] == "detect"
    assert np.linalg.norm(seq[-1][0][:3, 3] - T_br[:3, 3]) < 0.5 and tracker.challenger is None
    tracker.reset()
    assert tracker.previous is None and tracker.evidence == (np.inf, np.inf)


def test_free_space_mm_judges_a_place_whose_camera_would_see_through_tissue(y_prior):
    """Every anchor's own depth at its own pose: no ray's midpoint lies behind a wall. The trachea's depth at a
    pose deep in a main bronchus: most do (the trachea's far reach runs through the lung there), and with
    free_space_mm that share, times it, is added to the judge's residual; the fitted pose is the same."""
    _, bundle = y_prior
    wall = _wall(y_prior)
    assert all(wall.blocked_share(T, wall.points(d)) == 0 for T, d in zip(bundle.anchor_poses, bundle.anchor_depths))
    k = _anchor_near(bundle, 55.0)
    j = int(np.argmin(np.linalg.norm(bundle.anchor_positions - [-29.3, 0.0, 12.7], axis=1)))
    pts = wall.points(bundle.anchor_depths[k])
    share = wall.blocked_share(bundle.anchor_poses[j], pts)
    assert share > 0.5
    T_off, rms_off = wall.align(bundle.anchor_poses[j], pts, iterations=1)
    T_on, rms_on = _wall(y_prior, free_space_mm=3.0).align(bundle.anchor_poses[j], pts, iterations=1)
    assert np.allclose(T_on, T_off)
    assert rms_on == pytest.approx(rms_off + 3.0 * wall.blocked_share(T_on, pts))


def test_outlier_mm_judges_depth_that_lands_in_no_airway_without_moving_the_fit(y_prior):
    """A third of the trachea's depth pushed 3 times as far (beyond the wall by more than the gate): left out, the
    residual stays below 1 mm; with outlier_mm 4 each such point counts as 4 mm off (Huber weight 1/4), as the
    formula says, and the fitted pose is the same (the judge changes, not the fit)."""
    _, bundle = y_prior
    k = _anchor_near(bundle, 55.0)
    d = bundle.anchor_depths[k].astype(np.float64)
    d[: d.shape[0] // 3] *= 3.0
    T0 = bundle.anchor_poses[k]
    T_off, rms_off = _wall(y_prior).align(T0, _wall(y_prior).points(d))
    wall = _wall(y_prior, outlier_mm=4.0)
    pts = wall.points(d)
    T_on, rms_on = wall.align(T0, pts)
    dist, _ = wall.tree.query(pts @ T_on[:3, :3].T + T_on[:3, 3])
    n_out, n_in = np.count_nonzero(dist >= 8.0), np.count_nonzero(dist < 8.0)
    assert n_out > 20 and rms_off < 1.0 and np.allclose(T_on, T_off)
    # the points in the gate weigh about 1 each (most residuals are within huber_mm)
    assert rms_on == pytest.approx(np.sqrt((rms_off ** 2 * n_in + 4.0 * n_out) / (n_in + n_out / 4.0)), rel=0.1)
    assert rms_on > 2 * rms_off


def test_the_config_refuses_bad_numbers():
    for bad in ({"switch_margin_mm": -1.0}, {"max_depth_mm": 0.0}, {"stride": 0}, {"huber_mm": float("nan")},
                {"iterations": 0}, {"redetect_iterations": -1}, {"outlier_mm": -1.0},
                {"evidence_frames": -1}, {"free_space_mm": -1.0}, {"axis_gain": -0.1}, {"axis_gain": 1.5},
                {"axis_lateral_mm": -1.0}, {"axis_gain": 0.1, "evidence_frames": 5}):
        with pytest.raises(ValueError, match="WallAlignConfig"):
            WallAlignConfig(**bad)


def test_the_surface_round_trips_and_old_priors_have_none(y_prior, tmp_path):
    mesh, bundle = y_prior
    assert not bundle.has_surface
    old = bundle.save(tmp_path / "old.npz")
    assert not PriorBundle.load(old).has_surface
    bundle_s = replace(bundle, surface_points=np.asarray(mesh.vertices, np.float32),
                       surface_normals=np.asarray(mesh.vertex_normals, np.float32))
    loaded = PriorBundle.load(bundle_s.save(tmp_path / "new.npz"))
    assert loaded.has_surface and np.array_equal(loaded.surface_points, np.asarray(mesh.vertices, np.float32))
    with pytest.raises(BundleError, match="surface points and normals"):
        replace(bundle, surface_points=np.zeros((5, 3), np.float32))
    with pytest.raises(BundleError, match="surface points and normals"):
        replace(bundle, surface_points=np.zeros((5, 3), np.float32), surface_normals=np.zeros((4, 3), np.float32))
    with pytest.raises(BundleError, match="0 points, or non-finite"):
        replace(bundle, surface_points=np.zeros((0, 3), np.float32), surface_normals=np.zeros((0, 3), np.float32))
    bad = np.ones((5, 3), np.float32)
    bad[2, 1] = np.nan
    with pytest.raises(BundleError, match="non-finite"):
        replace(bundle, surface_points=bad, surface_normals=np.ones((5, 3), np.float32))


def test_add_surface_writes_the_airways_surface_and_refuses_another_airway(y_prior, tmp_path):
    """`gabl prior add-surface PRIOR AIRWAY`: the mesh the prior was built from (by its hash) is added in place;
    another airway is refused with the fix, and the prior is left as it was."""
    import trimesh

    from gabl_core.prior.bundle import mesh_sha256
    from gabl_core.prior.cli import main
    mesh, bundle = y_prior
    ply = tmp_path / "airway.ply"
    mesh.export(ply)
    loaded = trimesh.load(ply, process=False)
    prior = replace(bundle, source={**bundle.source, "sha256": mesh_sha256(loaded.vertices, loaded.faces)})
    path = prior.save(tmp_path / "prior.npz")
    other = tmp_path / "other.ply"
    mesh.copy().apply_translation([0.0, 0.0, 1.0]).export(other)
    before = path.read_bytes()
    with pytest.raises(GablError, match="is not the airway") as e:
        main(["add-surface", str(path), str(other)])
    assert "gabl prior build" in e.value.fix and path.read_bytes() == before
    assert main(["add-surface", str(path), str(ply)]) == 0
    got = PriorBundle.load(path)
    assert got.has_surface and len(got.surface_points) == int(np.ceil(2.0 * loaded.area))   # 2 per mm^2
    assert np.array_equal(got.anchor_depths, bundle.anchor_depths)
    with pytest.raises(GablError, match="does not record the file"):   # no AIRWAY, none recorded
        main(["add-surface", str(path)])
    recorded = replace(prior, source={**prior.source, "path": str(ply)}).save(tmp_path / "recorded.npz")
    assert main(["add-surface", str(recorded)]) == 0 and PriorBundle.load(recorded).has_surface


def test_bench_model_times_the_alignment_on_the_demo_airway():
    from training.bench_model import bench_wall
    rows = bench_wall(n=3)
    assert [r["step"].rsplit(": ", 1)[1] for r in rows] == ["one fit", "two fits"]
    assert all(r["p50_ms"] > 0 and r["p99_ms"] >= r["p50_ms"] for r in rows)


def test_the_detection_pull_moves_the_fit_only_where_the_wall_leaves_it_free(y_prior):
    """Only the wall within 30 mm seen (a straight stretch of trachea, the carina out of view): started 3 mm along
    the axis, the fit stays there without the pull, and with it moves most of the way to the centre it is pulled
    to; across the trachea the wall holds it against a pull to a centre 2 mm off."""
    _, bundle = y_prior
    k = _anchor_near(bundle, 85.0)
    T_true = bundle.anchor_poses[k]
    free, pulled = _wall(y_prior, max_depth_mm=30.0), _wall(y_prior, max_depth_mm=30.0, detection_pull=5.0)
    pts = free.points(bundle.anchor_depths[k])
    T0 = _moved(T_true, [0.0, 0.0, 3.0], 0.0)    # the camera looks down the trachea, along -z
    T_free, _ = free.align(T0, pts, T_true[:3, 3])
    T_pulled, _ = pulled.align(T0, pts, T_true[:3, 3])
    assert abs(T_free[2, 3] - T0[2, 3]) < 0.2 and abs(T_pulled[2, 3] - T_true[2, 3]) < 1.0
    T_side, _ = pulled.align(T_true, pts, T_true[:3, 3] + [2.0, 0.0, 0.0])
    assert np.linalg.norm(T_side[:2, 3] - T_true[:2, 3]) < 0.3


def test_a_persistent_redetection_is_taken_however_it_fits_and_an_off_frame_moves_nothing(y_prior):
    """switch_after_frames 3: a lock in the trachea refuses a re-detection in a main bronchus (a worse fit) twice,
    and takes it the third time in a row; a re-detection that jumps about (> consistent_mm) never persists. A
    frame with too few points leaves the state as it was (state / restore)."""
    _, bundle = y_prior
    k = _anchor_near(bundle, 55.0)
    T_true, depth = bundle.anchor_poses[k], bundle.anchor_depths[k]
    tracker = WallTracker(_wall(y_prior, switch_after_frames=3))
    tracker.update(T_true, depth)
    far = _in_bronchus(bundle)
    assert [tracker.update(far, depth)[2] for _ in range(3)] == ["previous", "previous", "detect"]
    jumpy = WallTracker(_wall(y_prior, switch_after_frames=3, consistent_mm=1.0))
    jumpy.update(T_true, depth)
    moves = [_moved(far, [dx, 0.0, 0.0], 0.0) for dx in (0.0, 2.0, 4.0, 6.0)]
    assert [jumpy.update(T, depth)[2] for T in moves] == ["previous"] * 4
    before = jumpy.state()
    assert jumpy.update(far, np.zeros_like(depth))[2] == "off"
    assert all(a is b for a, b in zip(jumpy.state(), before))


def test_decoded_depth_reads_the_networks_no_hit_cap_as_no_wall():
    from gabl_core.model.depth_conf import decode_depth, encode_depth
    d = np.array([[5.0, 50.0, 0.0, 250.0]])
    out = decode_depth(encode_depth(d, 10.0, 200.0), 10.0, 200.0)
    assert np.allclose(out[0, :2], [5.0, 50.0], rtol=1e-5) and np.all(np.isnan(out[0, 2:]))


def test_fit_scale_takes_up_a_depth_read_too_near(y_prior):
    """The trachea's exact depth shrunk by 15% (a network reading a wide airway as nearer), started 2 mm off:
    with fit_scale the fit comes back within 0.3 mm across the trachea at a residual under 0.3 mm; without, the
    shrunk points cannot fit the wall and the residual stays high."""
    _, bundle = y_prior
    k = _anchor_near(bundle, 55.0)
    T_true, d = bundle.anchor_poses[k], 0.85 * bundle.anchor_depths[k]
    scaled, plain = _wall(y_prior, fit_scale=True), _wall(y_prior)
    T0 = _moved(T_true, [2.0, 0.0, 0.0], 0.0)
    T_s, rms_s = scaled.align(T0, scaled.points(d))
    _, rms_p = plain.align(T0, plain.points(d))
    assert np.linalg.norm(T_s[:2, 3] - T_true[:2, 3]) < 0.3 and rms_s < 0.3 and rms_p > rms_s + 0.3


def test_gabl_prior_build_writes_the_surface(y_airway):
    from gabl_core.prior.anchors import AnchorConf
    from gabl_core.prior.build import PriorConf, build_prior
    mesh, tree = y_airway
    bundle = build_prior(mesh, PriorConf(anchors=AnchorConf(num_anchors=4), depth_size=(16, 16), progress=False),
                         tree=tree)
    assert bundle.has_surface and len(bundle.surface_points) == int(np.ceil(2.0 * mesh.area))
    assert np.allclose(np.linalg.norm(bundle.surface_normals, axis=1), 1.0, atol=1e-5)
