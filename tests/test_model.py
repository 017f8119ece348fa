"""The torch model: shapes, the GCN's normalisation, and the KV-cache step equal to the batched run."""
import numpy as np
import pytest
import torch

from gabl_core.model.gabl import GABL, parameter_counts
from gabl_core.model.gcn import AnchorGraphEncoder, normalized_adjacency
from gabl_core.model.posevec import pose_from_vector, pose_vector, relative_vector
from gabl_core.model.presets import PRESETS, get_preset
from gabl_core.geometry import look_at
from gabl_core.errors import GablError


def chain(K):
    a = torch.zeros(K, K)
    a[torch.arange(K - 1), torch.arange(1, K)] = 1
    return a + a.T


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return GABL(get_preset("tiny")).eval()


def test_shapes(tiny):
    c = tiny.conf
    K, B, S = 7, 2, 5
    emb = tiny.encode_anchors(torch.rand(K, 1, c.depth_size, c.depth_size) * 30, torch.randn(K, 9), chain(K))
    assert emb.shape == (K, c.embed_dim)
    out = tiny(torch.rand(B, S, 3, c.input_size, c.input_size), emb.expand(B, K, -1), torch.randn(B, S, 9),
               torch.rand(B, S) < 0.25, torch.randint(0, K, (B, S)))
    assert out["anchor_logits"].shape == (B, S, K)
    assert out["fine_pose"].shape == (B, S, 9) and out["fine_logvar"].shape == (B, S)
    assert out["track_pose"].shape == (B, S, 9) and out["track_logvar"].shape == (B, S)
    assert out["z_rgb"].shape == (B, S, c.embed_dim)


def test_gcn_matches_dense_normalised_adjacency():
    torch.manual_seed(1)
    A = chain(6)
    A[0, 5] = A[5, 0] = 1
    a_hat = normalized_adjacency(A)
    deg = A.sum(1) + 1
    assert torch.allclose(a_hat, (A + torch.eye(6)) / torch.sqrt(deg[:, None] * deg[None, :]))
    g = AnchorGraphEncoder(4, 1)
    x = torch.randn(6, 4)
    assert torch.allclose(g(x, A), a_hat @ g.layers[0](x), atol=1e-6)
    # the no-tree ablation ignores the graph
    g2 = AnchorGraphEncoder(4, 3, use_gcn=False)
    assert torch.allclose(g2(x, A), g2(x, torch.zeros(6, 6)))


@pytest.mark.parametrize("skip_rgb", [False, True])
def test_step_equals_batched_causal_run(skip_rgb):
    """Frame by frame with the sliding KV cache == one batched causal run, within and past the window
    (also with the heads reading z_video + z_rgb)."""
    torch.manual_seed(0)
    tiny = GABL(get_preset("tiny", skip_rgb=skip_rgb)).eval()
    c = tiny.conf
    if skip_rgb:   # the same weights without the skip: the heads' input differs by exactly z_rgb
        plain = GABL(get_preset("tiny")).eval()
        plain.load_state_dict(tiny.state_dict())
        x = torch.rand(1, 5, 3, c.input_size, c.input_size)
        with torch.no_grad():
            a, b = tiny(x, torch.randn(1, 9, c.embed_dim)), plain(x, torch.randn(1, 9, c.embed_dim))
        assert torch.allclose(a["z_video"], b["z_video"] + a["z_rgb"], atol=1e-5)
    W = c.transformer.window
    S = 2 * W + 5
    torch.manual_seed(2)
    rgb = torch.rand(1, S, 3, c.input_size, c.input_size)
    emb = torch.randn(9, c.embed_dim)
    with torch.no_grad():
        ref = tiny(rgb, emb[None])
        pk = torch.zeros(tiny.transformer.cache_shape())
        pv = torch.zeros_like(pk)
        for t in range(S):
            logits, idx, fine, flv, track, tlv, pk, pv = tiny.step(rgb[:, t], emb, pk, pv, torch.tensor([t]))
            assert torch.allclose(logits, ref["anchor_logits"][0, t], atol=1e-4), t
            assert int(idx) == int(ref["anchor_index"][0, t])
            assert torch.allclose(fine, ref["fine_pose"][0, t], atol=1e-4)
            assert torch.allclose(track, ref["track_pose"][0, t], atol=1e-4)
            assert torch.allclose(tlv, ref["track_logvar"][0, t:t + 1], atol=1e-4)


def test_window_limits_context(tiny):
    """Each layer sees W frames, so a frame more than L*(W-1) frames back cannot change the output
    (the state is of constant size); nearer frames do."""
    c = tiny.conf
    W, L = c.transformer.window, c.transformer.num_layers
    R = L * (W - 1)
    torch.manual_seed(3)
    x = torch.randn(1, R + 3, c.embed_dim)
    y = x.clone()
    y[0, 0] += 5
    with torch.no_grad():
        a, b = tiny.transformer(x), tiny.transformer(y)
    assert not torch.allclose(a[0, R], b[0, R])
    assert torch.allclose(a[0, R + 1:], b[0, R + 1:], atol=1e-5)


def test_offset_decode_is_exact_for_rotations_and_keeps_the_axis_where_the_6d_shrinks():
    """rotation_from_offset6d: a rotation's own 6D decodes to it (any roll, any tilt); an output that has
    shrunk towards 0 (the regressor cannot tell the roll) keeps the frame's optical axis, where
    Gram-Schmidt of the same numbers points anywhere."""
    from scipy.spatial.transform import Rotation

    from gabl_core.geometry import matrix_from_rot6d, rot6d_from_matrix, rotation_angle_deg, rotation_from_offset6d
    from gabl_core.model.posevec import pose_from_offset_vector
    R = Rotation.random(200, random_state=0).as_matrix()
    assert rotation_angle_deg(rotation_from_offset6d(rot6d_from_matrix(R)), R).max() < 1e-4
    T = look_at(np.array([[1.0, 2, 3]]), np.array([[1.0, 2, 9]]), np.array([0.3]))
    assert np.allclose(pose_from_offset_vector(pose_vector(T, 10.0), 10.0), T, atol=1e-5)
    shrunk = 0.1 * np.random.default_rng(0).normal(size=(500, 6))
    axis_deg = {f.__name__: np.degrees(np.arccos(np.clip(f(shrunk)[:, 2, 2], -1, 1)))
                for f in (rotation_from_offset6d, matrix_from_rot6d)}
    assert axis_deg["rotation_from_offset6d"].max() < 30 and axis_deg["rotation_from_offset6d"].mean() < 10
    assert axis_deg["matrix_from_rot6d"].mean() > 60
    D = rotation_from_offset6d(shrunk)
    assert np.allclose(D @ np.swapaxes(D, 1, 2), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(D), 1)
    # the expected 6D of a camera turned by a uniform roll about its axis is 0: the frame's own axis, any roll
    Z = rotation_from_offset6d(np.zeros(6))
    assert np.allclose(Z[:, 2], [0, 0, 1]) and np.allclose(Z @ Z.T, np.eye(3)) and np.isclose(np.linalg.det(Z), 1)
    # a partly shrunk, tilted prediction keeps its tilt in proportion to |a x b| (a prior, not the exact axis)
    T40 = Rotation.from_euler("xz", [40, 30], degrees=True).as_matrix()
    for s, lo, hi in ((1.0, 39.9, 40.1), (0.5, 10, 30), (0.14, 0, 8)):
        tilt = np.degrees(np.arccos(rotation_from_offset6d(s * rot6d_from_matrix(T40))[2, 2]))
        assert lo <= tilt <= hi, (s, tilt)


def test_pose_vectors_roundtrip():
    T = look_at(np.array([[1.0, 2, 3], [4, 5, 6]]), np.array([[1.0, 2, 9], [0, 0, 0]]), np.array([0.3, 2.0]))
    v = pose_vector(T, 10.0)
    assert v.shape == (2, 9)
    assert np.allclose(pose_from_vector(v, 10.0), T, atol=1e-5)
    rel = relative_vector(T[0], T[0], 1.0)
    assert np.allclose(rel, [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=1e-6)


def test_presets_are_data_and_ablations():
    assert set(PRESETS) >= {"paper", "realtime", "tiny"}
    with pytest.raises(GablError, match="unknown model preset"):
        get_preset("huge")
    m = GABL(get_preset("tiny", use_regressor=False, use_tracker=False, use_matcher=False)).eval()
    assert m.regressor is None and m.tracker is None and m.matcher is None
    out = m.step(torch.rand(1, 3, 32, 32), torch.randn(5, 32), torch.zeros(m.transformer.cache_shape()),
                 torch.zeros(m.transformer.cache_shape()), torch.tensor([0]))
    assert out[2].tolist() == [0, 0, 0, 1, 0, 0, 0, 1, 0]


def test_paper_preset_parameter_counts():
    counts = parameter_counts(GABL(get_preset("paper")))
    print(f"paper preset: Transformer {counts['transformer'] / 1e6:.2f}M (paper: 81.82M), total {counts['total'] / 1e6:.2f}M")
    assert 70e6 < counts["transformer"] < 100e6


def test_two_log_variances_split_translation_and_rotation():
    """logvar_parts 2: each head reports [.., 2] (translation, rotation); the loss gives each part its own
    Kendall term, so a large rotation error no longer sets the translation's weight."""
    from gabl_core.model.losses import uncertainty_mse
    torch.manual_seed(0)
    m = GABL(get_preset("tiny", logvar_parts=2)).eval()
    c, K, B, S = m.conf, 5, 2, 3
    emb = m.encode_anchors(torch.rand(K, 1, c.depth_size, c.depth_size) * 30, torch.randn(K, 9), chain(K))
    out = m(torch.rand(B, S, 3, c.input_size, c.input_size), emb.expand(B, K, -1))
    assert out["fine_logvar"].shape == (B, S, 2) and out["track_logvar"].shape == (B, S, 2)
    step = m.step(torch.rand(1, 3, c.input_size, c.input_size), emb, *[torch.zeros(m.transformer.cache_shape())] * 2,
                  torch.zeros(1, dtype=torch.int64))
    assert step[3].shape == (2,) and step[5].shape == (2,)
    pred, target = torch.zeros(4, 9), torch.zeros(4, 9)
    target[:, 0], target[:, 3:] = 0.1, 1.0                  # translation error 0.01, rotation error 6 per sample
    lv = torch.tensor([[np.log(0.01), np.log(6.0)]] * 4)
    assert uncertainty_mse(pred, lv, target).item() == pytest.approx(1 + np.log(0.01) + 1 + np.log(6.0), rel=1e-5)
    lv1 = torch.full((4,), float(np.log(6.01)))              # one log variance: the one the rotation sets
    assert uncertainty_mse(pred, lv1, target).item() == pytest.approx(1 + np.log(6.01), rel=1e-5)
    # the weight on the translation error: exp(-s_t) = 100 with two parts, 1 / 6.01 with one
    p2, p1 = pred.clone().requires_grad_(), pred.clone().requires_grad_()
    uncertainty_mse(p2, lv, target).backward()
    uncertainty_mse(p1, lv1, target).backward()
    assert (p2.grad[:, 0] / p1.grad[:, 0]).mean().item() == pytest.approx(100 * 6.01, rel=1e-4)
    with pytest.raises(ValueError, match="fits neither"):
        uncertainty_mse(pred, torch.zeros(4, 1), target)    # [..., 1] is not silently a second part
    with pytest.raises(GablError, match="logvar_parts"):
        get_preset("tiny", logvar_parts=3)
