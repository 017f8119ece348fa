"""A Bayes filter over the anchors: the scope moves along the airway, it does not teleport.

Not in the paper (its detector takes each frame's argmax anchor). The causal Transformer already
sees the last W frames, but nothing stops its argmax from hopping to a far branch for a frame or
two; a hop costs tens of mm. This filter keeps a belief b over the K anchors and, per frame,

    prior   = A @ b_prev              A[i, j] ~ (1 - jump) * N(geodesic(i, j); 0, sigma) + jump / K
    b       ~ softmax(power * logits) * prior
    anchor  = argmax b

where geodesic(i, j) is the distance along the anchor tree (mm, scipy.sparse.csgraph). The jump term
lets a confident, persistent detection pull the belief anywhere, so a wrong start is not a trap.
Cost: one [K, K] @ [K] product per frame (~0.1 ms at K = 512). Shared by the node and the evaluator
through the Localizer; `enabled=False` gives the paper's detector.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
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


def geodesic_distances(positions: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """positions: [K, 3] mm; edges: [E, 2] anchor indices -> [K, K] mm along the edges (inf: not connected)."""
    K = len(positions)
    # csr_matrix drops explicit zeros, which would cut an edge between coincident anchors.
    w = np.maximum(np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1), 1e-6)
    G = csr_matrix((w, (edges[:, 0], edges[:, 1])), shape=(K, K))
    return shortest_path(G, directed=False)


def transition_matrix(distances: np.ndarray, conf: AnchorFilterConfig) -> np.ndarray:
    """distances: [K, K] geodesic mm -> A [K, K], A[i, j] = P(anchor i now | anchor j before); columns sum to 1."""
    K = len(distances)
    A = np.exp(-0.5 * (distances / conf.sigma_mm) ** 2)      # inf (another component) -> 0
    A /= A.sum(0, keepdims=True)
    return (1.0 - conf.jump_prob) * A + conf.jump_prob / K


class AnchorFilter:
    """Stateful: `update` once per frame with the model's anchor logits, `reset` at a new video."""

    def __init__(self, positions: np.ndarray, edges: np.ndarray, conf: AnchorFilterConfig = AnchorFilterConfig()):
        """positions: [K, 3] mm; edges: [E, 2] (the prior bundle's anchor tree)."""
        self.conf = conf
        self.A = transition_matrix(geodesic_distances(np.asarray(positions, np.float64), np.asarray(edges)), conf)
        self.reset()

    def reset(self) -> None:
        self.belief: np.ndarray | None = None    # [K], sums to 1

    def update(self, logits: np.ndarray) -> int:
        """logits: [K] the model's anchor logits for this frame -> the filtered anchor index."""
        likelihood = softmax(self.conf.likelihood_power * np.asarray(logits, np.float64).reshape(-1))
        b = likelihood if self.belief is None else likelihood * (self.A @ self.belief)
        self.belief = b / b.sum()    # > 0: the prior is >= jump_prob / K everywhere, the softmax max >= 1 / K
        return int(self.belief.argmax())
