"""The photometric match (gabl_core/runtime/photometric.py): the simulator's real rendering of the Y airway
of conftest, shaded frames against the anchors' depth maps."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gabl_core.camera import Intrinsics
from gabl_core.runtime.photometric import PhotometricConfig, PhotometricMatch
from gabl_core.sim.appearance import sample_appearance
from gabl_core.sim.scope import VirtualScope
from gabl_core.runtime.depth_match import DepthMatch


def _rolled(T: np.ndarray, deg: float) -> np.ndarray:
    T = T.copy()
    T[:3, :3] = T[:3, :3] @ Rotation.from_euler("z", deg, degrees=True).as_matrix()
    return T


@pytest.fixture(scope="module")
def shaded(y_airway, y_prior):
    """(bundle, picks, rolls, rgb [4, 128, 128, 3], intrinsics): simulator video frames at 4 of the Y's anchor
    poses, each turned about its optical axis, at the model input size (twice the depth maps')."""
    mesh, tree = y_airway
    _, bundle = y_prior
    intr = Intrinsics.snrlab().scaled(128)
    match = PhotometricMatch(bundle.anchor_depths, bundle.intrinsics)
    # the anchors whose views vary most around the axis: in a straight tube every roll looks alike
    spread = DepthMatch(bundle.anchor_depths, bundle.intrinsics).descriptor(bundle.anchor_depths).std(-1).mean(-1)
    picks = [int(k) for k in np.argsort(-spread)[:4]]
    rolls = [0.0, 45.0, -100.0, 170.0]
    poses = np.stack([_rolled(bundle.anchor_poses[k], r) for k, r in zip(picks, rolls)])
    with VirtualScope(mesh, tree, intr, bundle.intrinsics, sample_appearance(5)) as scope:
        rgb = scope.rgb(poses, seed=5)
    return bundle, match, picks, rolls, rgb, intr


def test_a_shaded_frame_scores_its_own_anchor_highest_and_finds_its_roll(shaded):
    """-0.5 log(intensity) of the rendered video is log depth up to an offset: an anchor within 6 mm of the
    frame's own has the best NCC (0.6-0.9 here: texture, vessels, highlights), and the best roll is the camera's, to within the descriptor's resolution or half
    a turn (a Y bifurcation's two equal daughters look alike turned by 180 degrees)."""
    bundle, match, picks, rolls, rgb, intr = shaded
    res = 360 / match.conf.angles
    hits, roll_ok = 0, 0
    for k, r, img in zip(picks, rolls, rgb):
        ncc, roll = match.scores(img, intr)
        assert ncc.shape == roll.shape == (bundle.num_anchors,) and np.all(np.abs(ncc) <= 1 + 1e-6)
        near = np.linalg.norm(bundle.anchor_positions - bundle.anchor_positions[k], axis=1) < 6.0
        hits += bool(near[int(ncc.argmax())])
        assert ncc[k] > 0.5 and ncc.max() > 0.75, (k, ncc[k], ncc.max())
        err = abs((np.degrees(roll[k]) - r + 180) % 360 - 180)
        roll_ok += err <= res or abs(err - 180) <= res
        assert min(err, abs(err - 180)) <= 2 * res, (k, r, np.degrees(roll[k]))
    assert hits >= 3 and roll_ok >= 3, (hits, roll_ok)


def test_a_frame_of_another_camera_is_sampled_on_the_same_rays(y_prior):
    """A frame whose camera has half the depth maps' focal length (a wider view, same pixel size) is sampled
    where the same rays fall in it: a pattern drawn in ray space gives the same descriptor in both cameras."""
    _, bundle = y_prior
    match = PhotometricMatch(bundle.anchor_depths, bundle.intrinsics)
    d = bundle.intrinsics
    wide = Intrinsics(d.width, d.height, d.fx / 2, d.fy / 2, d.cx, d.cy)

    def draw(intr):   # intensity from the ray's direction only: (x, y) / z on the image plane
        v, u = np.mgrid[0:intr.height, 0:intr.width].astype(float)
        x, y = (u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy
        p = 40 + 150 * np.exp(-3 * (x ** 2 + y ** 2)) * (1.2 + np.cos(np.arctan2(y, x)))
        return np.repeat(np.clip(p, 0, 255).astype(np.uint8)[..., None], 3, axis=2)

    a, b = match.descriptor(draw(d), d), match.descriptor(draw(wide), wide)
    assert float((a * b).sum()) > 0.98                 # NCC of the two descriptors (both unit-norm)


def test_the_same_rays_at_any_image_size(shaded):
    """The frame is sampled on the anchors' rays whatever its size: a 256 px frame (its 128 px frame
    upsampled) scores as the 128 px one does."""
    import cv2
    bundle, match, picks, rolls, rgb, intr = shaded
    big = cv2.resize(rgb[1], (256, 256), interpolation=cv2.INTER_LINEAR)
    a, ra = match.scores(rgb[1], intr)
    b, rb = match.scores(big, intr.scaled(256))
    assert int(a.argmax()) == int(b.argmax()) and np.abs(a - b).max() < 0.05


def test_a_black_or_flat_frame_scores_nothing_and_has_no_roll(y_prior):
    """No shading (a covered lens, a blank frame, grey behind the FoV mask): NCC exactly 0 for every anchor,
    so the model's logits decide, and the roll is unknown (NaN), so the model's rotation stays."""
    from gabl_core.runtime import prepare_image
    _, bundle = y_prior
    match = PhotometricMatch(bundle.anchor_depths, bundle.intrinsics)
    for value in (0, 37, 128, 255):
        for img in (np.full((64, 64, 3), value, np.uint8), prepare_image(np.full((64, 64, 3), value, np.uint8), 64)):
            ncc, roll = match.scores(img, bundle.intrinsics)
            assert np.all(ncc == 0) and np.all(np.isnan(roll)), value


def test_anchor_depths_without_a_hit_count_as_far(y_prior):
    """0, inf or NaN in an anchor's depth map is a ray that hit nothing: as far as no_hit_mm, never NaN."""
    _, bundle = y_prior
    d = bundle.anchor_depths[:3].copy()
    d[0, :5], d[1, :5], d[2, :5] = 0.0, np.inf, np.nan
    far = d.copy()
    far[:, :5] = PhotometricConfig().no_hit_mm
    img = np.random.default_rng(1).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    a = PhotometricMatch(d, bundle.intrinsics).scores(img, bundle.intrinsics)
    b = PhotometricMatch(far, bundle.intrinsics).scores(img, bundle.intrinsics)
    assert np.all(np.isfinite(a[0])) and np.allclose(a[0], b[0]) and np.allclose(a[1], b[1])


def test_an_anchor_without_relief_in_a_shaded_frame_has_roll_zero(y_prior):
    """An anchor whose depth is the same on every ray (all no-hit) scores 0 and keeps its own rotation
    (roll 0) in a shaded frame; only a frame without shading has no roll (NaN)."""
    _, bundle = y_prior
    d = bundle.anchor_depths[:3].copy()
    d[1] = 0.0
    img = np.random.default_rng(2).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    ncc, roll = PhotometricMatch(d, bundle.intrinsics).scores(img, bundle.intrinsics)
    assert ncc[1] == 0 and roll[1] == 0 and np.all(np.isfinite(roll))


@pytest.mark.parametrize("bad", [dict(weight=-1.0), dict(weight=float("nan")), dict(rings=0),
                                 dict(angles=2), dict(radius_frac=0.0), dict(radius_frac=1.5),
                                 dict(blur_px=-1.0), dict(blur_px=float("inf")), dict(min_intensity=0.0),
                                 dict(no_hit_mm=-5.0), dict(no_hit_mm=float("nan"))])
def test_bad_numbers_are_refused(bad):
    with pytest.raises(ValueError, match="PhotometricConfig"):
        PhotometricConfig(**bad)


@pytest.mark.parametrize("radii", [[2.0, 8.0, 14.0], [2.0, 16.0, 25.0]])   # inside; past the edges
def test_the_ring_sampler_is_bilinear_interpolation(radii):
    """polar_sampler's sparse matrix gives what scipy's bilinear map_coordinates gives on the same rings
    (fx != fy), and past the image's edges its nearest pixel (mode 'nearest')."""
    from scipy.ndimage import map_coordinates

    from gabl_core.runtime.photometric import polar_sampler, sample_polar
    intr = Intrinsics(40, 32, 30.0, 27.0, 19.3, 15.8)
    radii, M = np.array(radii), 16
    img = np.random.default_rng(0).normal(size=(2, 32, 40))
    a = np.linspace(0, 2 * np.pi, M, endpoint=False)
    coords = [intr.cy + radii[:, None] * (27.0 / 30.0) * np.sin(a), intr.cx + radii[:, None] * np.cos(a)]
    want = np.stack([map_coordinates(x, coords, order=1, mode="nearest") for x in img])
    assert np.allclose(sample_polar(img, polar_sampler(intr, radii, M), M), want, atol=1e-5)


def test_ring_correlation_is_every_roll_of_every_anchor():
    """corr[q, k, m] = sum Q[q, r, a + m] A[k, r, a], the definition the roll's sign follows."""
    from gabl_core.runtime.photometric import anchor_spectra, ring_correlation
    rng = np.random.default_rng(0)
    Q, A = rng.normal(size=(3, 4, 16)), rng.normal(size=(5, 4, 16))
    want = np.array([[[(np.roll(q, -m, axis=-1) * k).sum() for m in range(16)] for k in A] for q in Q])
    assert np.allclose(ring_correlation(Q, anchor_spectra(A), 16), want)
    assert np.allclose(ring_correlation(Q[1:2], anchor_spectra(A), 16), want[1:2])   # one frame: the runtime's path


def test_bench_model_times_the_match():
    """`gabl bench model` prints the match's time per frame beside the model step's."""
    from training.bench_model import bench_photometric
    row = bench_photometric((128, 128), (64, 64), anchors=16, n=5)
    assert row["step"] == "photometric match 128x128 vs K=16 anchors at 64x64" and 0 < row["p50_ms"] <= row["p99_ms"]
