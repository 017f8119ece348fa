"""The Bayes filter over the anchor tree (gabl_core/runtime/anchor_filter.py)."""
import numpy as np
import pytest

from gabl_core.runtime.anchor_filter import AnchorFilter, AnchorFilterConfig, geodesic_distances, transition_matrix

# A Y: a trunk 0-1-2 (2 mm apart along z), then two branches 3-4 (x > 0) and 5-6 (x < 0) from anchor 2.
POS = np.array([[0, 0, 0], [0, 0, 2], [0, 0, 4], [3, 0, 8], [6, 0, 12], [-3, 0, 8], [-6, 0, 12]], float)
EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [2, 5], [5, 6]])


def logits_for(k, strength=3.0, K=len(POS)):
    x = np.zeros(K)
    x[k] = strength
    return x


def test_geodesic_distances_follow_the_tree_not_the_straight_line():
    D = geodesic_distances(POS, EDGES)
    assert D[0, 2] == pytest.approx(4.0) and D[2, 4] == pytest.approx(10.0)
    assert D[4, 6] == pytest.approx(20.0)                   # through the bifurcation, not the 12 mm chord
    assert np.allclose(D, D.T) and np.allclose(np.diag(D), 0)
    # two coincident anchors stay connected (csr_matrix would drop a zero-length edge)
    D2 = geodesic_distances(np.array([[0, 0, 0], [0, 0, 0], [0, 0, 5.0]]), np.array([[0, 1], [1, 2]]))
    assert np.isfinite(D2).all() and D2[0, 2] == pytest.approx(5.0)


def test_motion_kernel_is_sparse_column_stochastic_and_follows_the_tree():
    conf = AnchorFilterConfig(sigma_mm=2.0, jump_prob=0.05)
    M = transition_matrix(POS, EDGES, conf).toarray()
    assert np.allclose(M.sum(0), 1.0) and (M >= 0).all()
    assert M[1, 0] > M[2, 0] > 0 and M[6, 0] == 0           # nearer along the tree = likelier; beyond 4 sigma: 0
    # built a few sources at a time, it is the same matrix
    assert np.allclose(transition_matrix(POS, EDGES, conf, chunk=2).toarray(), M)
    # against the dense formula on the geodesic distances
    D = geodesic_distances(POS, EDGES)
    K = np.where(D <= 8.0, np.exp(-0.5 * (D / 2.0) ** 2), 0.0)
    assert np.allclose(M, K / K.sum(0, keepdims=True))


def test_update_is_the_bayes_rule_with_the_jump_floor():
    conf = AnchorFilterConfig(sigma_mm=3.0, jump_prob=0.05, likelihood_power=0.5)
    f = AnchorFilter(POS, EDGES, conf)
    rng = np.random.default_rng(1)
    x0, x1 = rng.normal(size=len(POS)), rng.normal(size=len(POS))
    f.update(x0)
    b0 = np.exp(0.5 * x0) / np.exp(0.5 * x0).sum()
    assert np.allclose(f.belief, b0)
    f.update(x1)
    M = transition_matrix(POS, EDGES, conf).toarray()
    b1 = np.exp(0.5 * x1) * (0.95 * M @ b0 + 0.05 / len(POS))
    assert np.allclose(f.belief, b1 / b1.sum())


def test_a_one_frame_hop_is_rejected_and_a_persistent_one_followed():
    f = AnchorFilter(POS, EDGES, AnchorFilterConfig(sigma_mm=3.0, jump_prob=0.01))
    assert [f.update(logits_for(k)) for k in (0, 1, 2, 3)] == [0, 1, 2, 3]   # walking along the tree
    assert f.update(logits_for(6)) == 3                      # one frame in the other branch: a glitch
    assert [f.update(logits_for(k)) for k in (3, 4)] == [3, 4]
    ks = [f.update(logits_for(6)) for _ in range(4)]         # the detection insists: believe it
    assert ks[0] == 4 and ks[-1] == 6
    assert np.isclose(f.belief.sum(), 1.0)
    f.reset()
    assert f.belief is None and f.update(logits_for(6)) == 6   # a new video: no memory


def test_without_a_previous_belief_it_is_the_argmax():
    f = AnchorFilter(POS, EDGES)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=len(POS))
        f.reset()
        assert f.update(x) == int(x.argmax())


def test_the_spread_is_large_when_the_belief_is_split_between_branches():
    """spread(): sum_j b_j (p_j - c)(p_j - c)^T. A belief on one anchor, about it: 0; split evenly between
    the two branch tips (12 mm apart in x), about one of them: 0.5 * 12^2 along x, nothing across."""
    f = AnchorFilter(POS, EDGES)
    f.update(logits_for(4, strength=50.0))
    assert np.allclose(f.spread(POS, POS[4]), 0.0, atol=1e-12)
    f.belief = np.zeros(len(POS))
    f.belief[[4, 6]] = 0.5
    S = f.spread(POS, POS[4])
    assert S[0, 0] == pytest.approx(72.0) and np.allclose(S[1:, :], 0) and np.allclose(S[:, 1:], 0)


@pytest.mark.parametrize("bad", [dict(sigma_mm=0.0), dict(sigma_mm=float("nan")), dict(jump_prob=0.0),
                                 dict(jump_prob=1.5), dict(likelihood_power=-1.0)])
def test_bad_numbers_are_refused_by_name(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        AnchorFilterConfig(**bad)
