"""A Bayes filter over the anchors: the scope moves along the airway, it does not teleport.

Not in the paper (its detector takes each frame's argmax anchor). The causal Transformer already
sees the last W frames, but nothing stops its argmax from hopping to a far branch for a frame or
two; a hop costs tens of mm. This filter keeps a belief b over the K anchors and, per frame,

    prior   = (1 - jump) M @ b_prev + jump / K       M[i, j] ~ N(geodesic(i, j); 0, sigma), columns sum to 1
    b       ~ softmax(power * logits) * prior
    anchor  = argmax b

where geodesic(i, j) is the distance along the anchor tree (mm, scipy.sparse.csgraph). The jump term
lets a confident, persistent detection pull the belief anywhere, so a wrong start is not a trap.
Cost: one sparse product per frame (M keeps the anchors within 4 sigma along the tree). Shared by the
node and the evaluator through the Localizer; `enabled=False` gives the paper's detector.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.special import softmax


@dataclass(frozen=True)
class AnchorFilterConfig:
    """Numbers of the filter, chosen on the validation airways (docs/model.md, "The anchor filter")."""
    enabled: bool = True
    sigma_mm: float = 2.0            # geodesic motion per processed frame (max scope speed 15 mm/s = 0.5 mm
                                     # per frame at 30 Hz; the slack covers dropped frames and anchor spacing)
    jump_prob: float = 0.01          # per-frame chance that the scope is anywhere (recovery from a wrong lock)
    likelihood_power: float = 1.0    # temper the model's softmax (it already pools W frames)

    def __post_init__(self):
        if not (np.isfinite(self.sigma_mm) and self.sigma_mm > 0):
            raise ValueError(f"AnchorFilterConfig.sigma_mm must be a finite number > 0, got {self.sigma_mm}")
        if not (0 < self.jump_prob <= 1):
            raise ValueError(f"AnchorFilterConfig.jump_prob must be in (0, 1], got {self.jump_prob}")
        if not (np.isfinite(self.likelihood_power) and self.likelihood_power > 0):
            raise ValueError(f"AnchorFilterConfig.likelihood_power must be a finite number > 0, "
                             f"got {self.likelihood_power}")


def geodesic_distances(positions: np.ndarray, edges: np.ndarray, sources: np.ndarray | None = None,
                       limit: float = np.inf) -> np.ndarray:
    """positions: [K, 3] mm; edges: [E, 2] anchor indices; sources: [S] (None: all K)
    -> [S, K] mm along the edges from each source (inf: farther than `limit`, or not connected)."""
    K = len(positions)
    # csr_matrix drops explicit zeros, which would cut an edge between coincident anchors.
    w = np.maximum(np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1), 1e-6)
    G = csr_matrix((w, (edges[:, 0], edges[:, 1])), shape=(K, K))
    return dijkstra(G, directed=False, indices=np.arange(K) if sources is None else sources, limit=limit)


def transition_matrix(positions: np.ndarray, edges: np.ndarray, conf: AnchorFilterConfig,
                      chunk: int = 256) -> csr_matrix:
    """The motion kernel M [K, K] sparse, M[i, j] = P(anchor i now | anchor j before, no jump) ~
    N(geodesic(i, j); 0, sigma), cut at 4 sigma; columns sum to 1. The jump term is added in `update`.
    Distances come `chunk` sources at a time, so memory stays O(chunk K) for the thousands of anchors of
    a long tree (prior/anchors.py: anchor_count)."""
    K = len(positions)
    rows, cols, vals = [], [], []
    for start in range(0, K, chunk):
        src = np.arange(start, min(start + chunk, K))
        D = geodesic_distances(positions, edges, src, limit=4.0 * conf.sigma_mm)   # [S, K], row j = column j
        j, i = np.nonzero(np.isfinite(D))
        k = np.exp(-0.5 * (D[j, i] / conf.sigma_mm) ** 2)
        k /= np.bincount(j, weights=k, minlength=len(src))[j]                   # each source's column sums to 1
        rows.append(i), cols.append(src[j]), vals.append(k)
    return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(K, K))


class AnchorFilter:
    """Stateful: `update` once per frame with the model's anchor logits, `reset` at a new video."""

    def __init__(self, positions: np.ndarray, edges: np.ndarray, conf: AnchorFilterConfig = AnchorFilterConfig()):
        """positions: [K, 3] mm; edges: [E, 2] (the prior bundle's anchor tree)."""
        self.conf = conf
        self.motion = transition_matrix(np.asarray(positions, np.float64), np.asarray(edges), conf)
        self.reset()

    def reset(self) -> None:
        self.belief: np.ndarray | None = None    # [K], sums to 1

    def update(self, logits: np.ndarray) -> int:
        """logits: [K] the model's anchor logits for this frame -> the filtered anchor index."""
        likelihood = softmax(self.conf.likelihood_power * np.asarray(logits, np.float64).reshape(-1))
        if self.belief is None:
            b = likelihood
        else:   # prior = (1 - jump) M b + jump / K (b sums to 1): >= jump / K everywhere
            jump = self.conf.jump_prob
            b = likelihood * ((1.0 - jump) * (self.motion @ self.belief) + jump / len(likelihood))
        self.belief = b / b.sum()    # > 0: the prior is, and the softmax's largest entry is >= 1 / K
        return int(self.belief.argmax())

    def spread(self, points: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """points: [K, 3] mm, one per anchor (what the scope's position would be were it anchor j), centre:
        [3] mm -> [3, 3] mm^2, sum_j b_j (p_j - c)(p_j - c)^T, symmetric: how far the belief reaches from
        the estimate (large when it is split between branches)."""
        d = np.asarray(points, np.float64) - np.asarray(centre, np.float64)
        S = (d * self.belief[:, None]).T @ d
        return 0.5 * (S + S.T)   # exactly symmetric: the product is not, by an ulp
