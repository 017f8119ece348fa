"""The anchor graph encoder: a GCN over the anchor tree (Kipf & Welling), or the no-tree ablation."""
from __future__ import annotations

import torch
from torch import nn


def normalized_adjacency(adjacency: torch.Tensor) -> torch.Tensor:
    """adjacency: [K, K] 0/1 symmetric, no self loops -> D^-1/2 (A + I) D^-1/2: [K, K]."""
    a = adjacency + torch.eye(adjacency.shape[0], dtype=adjacency.dtype, device=adjacency.device)
    d = a.sum(dim=1).rsqrt()
    return d[:, None] * a * d[None, :]


class AnchorGraphEncoder(nn.Module):
    """x: [K, D] node features, adjacency: [K, K] -> [K, D].

    GCN layer: X <- Â X W (+ b), SiLU between layers (not after the last: the output is compared by
    inner products with video embeddings). With use_gcn=False, Â is dropped (the paper's ablation:
    linear layers without the tree).
    """

    def __init__(self, dim: int, num_layers: int = 3, use_gcn: bool = True):
        super().__init__()
        self.use_gcn = use_gcn
        self.layers = nn.ModuleList(nn.Linear(dim, dim) for _ in range(num_layers))
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
        # Â X = D^-1/2 A D^-1/2 X + D^-1 X (no K x K identity: K stays a dynamic ONNX axis).
        d = (adjacency.sum(1, keepdim=True) + 1).rsqrt() if self.use_gcn else None
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if d is not None:
                x = d * (adjacency @ (d * x)) + d * d * x
            if i < len(self.layers) - 1:
                x = self.act(x)
        if d is None:
            # Keep `adjacency` a graph input of the ablation's ONNX export (the exporter drops unused
            # inputs), so every export has the same contract.
            x = x + 0.0 * adjacency.sum()
        return x
