"""A tiny synthetic dataset in the format of docs/architecture.md ("Dataset on disk"), for the model
tests: random-ish frames along a straight airway and a prior bundle built by hand (no rendering)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gabl_core.airway.tree import Branch, CenterlineTree
from gabl_core.camera import Intrinsics
from gabl_core.geometry import look_at
from gabl_core.prior.bundle import PriorBundle


def make_case(path: Path, seed: int, num_frames: int = 40, num_anchors: int = 12, size: int = 48,
              depth_size: int = 16) -> Path:
    rng = np.random.default_rng(seed)
    n_nodes = 60
    pts = np.stack([np.zeros(n_nodes), np.zeros(n_nodes), np.linspace(0, 59, n_nodes)], 1) + rng.normal(0, 0.2, (n_nodes, 3))
    tree = CenterlineTree(points=pts, radii=np.full(n_nodes, 5.0),
                          edges=np.stack([np.arange(n_nodes - 1), np.arange(1, n_nodes)], 1), root=0,
                          node_branch=np.zeros(n_nodes, np.int64),
                          branches=[Branch(0, -1, 0, list(range(n_nodes)), "trachea")])
    nodes = np.linspace(0, n_nodes - 2, num_anchors).astype(int)
    roll = rng.uniform(0, 2 * np.pi, num_anchors)
    poses_a = look_at(pts[nodes], pts[nodes + 1], roll)
    bundle = PriorBundle(tree=tree, anchor_positions=pts[nodes], anchor_poses=poses_a, anchor_roll=roll,
                         anchor_node=nodes, anchor_edges=np.stack([np.arange(num_anchors - 1), np.arange(1, num_anchors)], 1),
                         anchor_depths=rng.uniform(0, 40, (num_anchors, depth_size, depth_size)).astype(np.float32),
                         intrinsics=Intrinsics.snrlab().scaled(depth_size),
                         canonical_from_ct=np.eye(4), source={"name": f"synthetic_{seed}", "sha256": "0", "frame": "unknown", "units": "mm"})
    z = np.linspace(2, 55, num_frames) + rng.normal(0, 0.3, num_frames)
    eye = np.stack([rng.normal(0, 1, num_frames), rng.normal(0, 1, num_frames), z], 1)
    poses = look_at(eye, eye + np.array([0, 0, 5.0]) + rng.normal(0, 0.5, (num_frames, 3)), rng.uniform(0, 6.28, num_frames))
    # rgb "sees" the depth along the camera's z so the task is learnable in principle
    rgb = (rng.uniform(0, 255, (num_frames, size, size, 3)) * 0.3 + (z[:, None, None, None] * 4)).clip(0, 255).astype(np.uint8)
    depth = rng.uniform(0, 40, (num_frames, depth_size, depth_size)).astype(np.float16)
    path.mkdir(parents=True)
    bundle.save(path / "prior.npz")
    np.save(path / "rgb.npy", rgb)
    np.save(path / "depth.npy", depth)
    np.save(path / "poses.npy", poses)
    np.save(path / "branch.npy", np.zeros(num_frames, np.int64))
    meta = {"version": 1, "intrinsics": Intrinsics.snrlab().scaled(size).to_dict(),
            "depth_intrinsics": Intrinsics.snrlab().scaled(depth_size).to_dict(), "fps": 30,
            "num_frames": num_frames, "seed": seed, "airway": {"name": "synthetic", "sha256": "0", "kind": "procedural", "path": ""},
            "depth_size": [depth_size, depth_size], "stamps_ns": 0, "appearance": {}}
    (path / "meta.json").write_text(json.dumps(meta))
    return path


def make_dataset(root: Path, cases: int = 2, **kw) -> Path:
    for i in range(cases):
        make_case(root / f"case_{i:04d}", seed=i, **kw)
    return root
