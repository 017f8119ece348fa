"""Builders for the runtime tests: a small prior bundle on a hand-made Y centerline, a contract-shaped
ONNX pair exported from tiny torch modules (plumbing fixture; the real model's agreement tests live
with the model), and a tiny dataset case in the docs/architecture.md format."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from gabl_core.airway.tree import Branch, CenterlineTree
from gabl_core.camera import Intrinsics
from gabl_core.prior.anchors import AnchorConf, make_anchors
from gabl_core.prior.bundle import PriorBundle

INPUT, DEPTH, D, L, HKV, WIN, DH = 32, 16, 16, 2, 2, 8, 4
# 1 mm along the anchor camera's x; the rotation columns of a 20 deg tilt and 50 deg roll, shrunk to 0.4 (as a
# regressor unsure of the roll outputs them), so decoding by Gram-Schmidt and by the chordal estimate differ.
_R_FINE = Rotation.from_euler("xz", [20, 50], degrees=True).as_matrix()
FINE_VEC = np.concatenate([[0.1, 0.0, 0.0], 0.4 * _R_FINE[:, 0], 0.4 * _R_FINE[:, 1]]).astype(np.float32)
TRACK_VEC = np.array([0.0, 0.0, 0.5, 1, 0, 0, 0, 1, 0], np.float32)   # 0.5 mm forward


def y_tree(step_mm: float = 2.0) -> CenterlineTree:
    """Trachea along +z from the origin (60 mm), two main bronchi from the carina (30 mm)."""
    def line(a, b):
        n = int(round(np.linalg.norm(np.subtract(b, a)) / step_mm))
        return np.asarray(a, float) + (np.subtract(b, a)) * (np.arange(n + 1) / n)[:, None]
    carina = np.array([0.0, 0.0, 60.0])
    tr = line([0, 0, 0], carina)
    pts, nb, edges = [tr], [np.zeros(len(tr), int)], [(i, i + 1) for i in range(len(tr) - 1)]
    branches = [Branch(0, -1, 0, list(range(len(tr))), "trachea")]
    start = len(tr)
    for bid, (name, tip) in enumerate([("right main bronchus", [-20, 0, 82]), ("left main bronchus", [20, 0, 82])], 1):
        seg = line(carina, tip)[1:]
        nodes = list(range(start, start + len(seg)))
        edges += [(len(tr) - 1, nodes[0])] + [(a, a + 1) for a in nodes[:-1]]
        pts.append(seg), nb.append(np.full(len(seg), bid))
        branches.append(Branch(bid, 0, 1, nodes, name))
        start += len(seg)
    P = np.concatenate(pts)
    return CenterlineTree(points=P, radii=np.full(len(P), 5.0), edges=np.asarray(edges, np.int64), root=0,
                          node_branch=np.concatenate(nb), branches=branches)


def make_bundle(num_anchors: int = 12, depth: int = DEPTH, seed: int = 0) -> PriorBundle:
    tree = y_tree()
    nodes, edges, poses, roll = make_anchors(tree, AnchorConf(num_anchors=num_anchors, seed=seed, max_spacing_mm=None))
    rng = np.random.default_rng(seed)
    C = np.eye(4)
    C[:3, 3] = -tree.points[30]  # carina at the origin of the canonical frame
    return PriorBundle(tree=tree, anchor_positions=tree.points[nodes], anchor_poses=poses, anchor_roll=roll,
                       anchor_node=nodes, anchor_edges=edges,
                       anchor_depths=rng.uniform(5, 50, (num_anchors, depth, depth)).astype(np.float32),
                       intrinsics=Intrinsics.snrlab().scaled(depth), canonical_from_ct=C,
                       source={"name": "y", "sha256": "0", "frame": "unknown", "units": "mm"})


def export_tiny_model(out: Path, model_hash: str = "tiny0000", input_size: int = INPUT,
                      fine_frame: str | None = None, fine_vec: np.ndarray = FINE_VEC) -> Path:
    """Two ONNX graphs with the contract's names, shapes and metadata, from tiny torch modules:
    anchor logits from the image, constant fine/track offsets (FINE_VEC, TRACK_VEC) so decoding can be
    checked exactly, and a sliding-window KV cache that shifts in one new entry per frame.
    fine_frame: the metadata key's value (None: absent, as in exports that predate it); fine_vec: the
    constant fine offset (NaN: a broken model)."""
    import onnx
    import torch

    torch.manual_seed(0)

    class Anchor(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.pose, self.depth = torch.nn.Linear(9, D), torch.nn.Linear(1, D)

        def forward(self, anchor_depth, anchor_pose, adjacency):
            A = adjacency + torch.eye(adjacency.shape[0])
            dinv = A.sum(1).rsqrt()
            x = self.pose(anchor_pose) + self.depth(anchor_depth.mean((1, 2, 3))[:, None] / 50)
            return (dinv[:, None] * A * dinv[None]) @ x

    class Frame(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.rgb = torch.nn.Linear(3 * 16, D)
            self.kv = torch.nn.Linear(D, HKV * DH)

        def forward(self, rgb, anchor_embedding, past_key, past_value, position):
            f = self.rgb(torch.nn.functional.adaptive_avg_pool2d(rgb, 4).reshape(1, -1))[0]   # [D]
            logits = anchor_embedding @ f
            new = (self.kv(f) + position.float() * 1e-3).reshape(1, HKV, 1, DH).expand(L, HKV, 1, DH)
            pk = torch.cat([past_key[:, :, 1:], new], 2)
            pv = torch.cat([past_value[:, :, 1:], new * 2], 2)
            z = 0 * f.sum()
            return (logits, logits.argmax().reshape(1), torch.tensor(fine_vec, dtype=torch.float32) + z, (z - 2.0).reshape(1),
                    torch.tensor(TRACK_VEC) + z, (z - 4.0).reshape(1), pk, pv)

    out.mkdir(parents=True, exist_ok=True)
    K = 12
    meta = {"gabl_version": "test", "preset": "fixture", "input_size": f"{input_size},{input_size}",
            "depth_size": f"{DEPTH},{DEPTH}",
            "intrinsics": json.dumps(Intrinsics.snrlab().scaled(input_size).to_dict()),
            "depth_intrinsics": json.dumps(Intrinsics.snrlab().scaled(DEPTH).to_dict()),
            "embed_dim": str(D), "window": str(WIN), "num_layers": str(L), "kv_heads": str(HKV),
            "head_dim": str(DH), "model_hash": model_hash,
            "pose_scale": json.dumps({"fine_mm": 10.0, "track_mm": 1.0, "pose_input_mm": 100.0})}
    if fine_frame is not None:
        meta["fine_frame"] = fine_frame
    kv = torch.zeros(L, HKV, WIN, DH)
    graphs = [
        (Anchor(), (torch.rand(K, 1, DEPTH, DEPTH), torch.rand(K, 9), torch.zeros(K, K)),
         ["anchor_depth", "anchor_pose", "adjacency"], ["anchor_embedding"], "anchor_encoder.onnx",
         {"anchor_depth": {0: "K"}, "anchor_pose": {0: "K"}, "adjacency": {0: "K", 1: "K"}, "anchor_embedding": {0: "K"}}),
        (Frame(), (torch.rand(1, 3, input_size, input_size), torch.rand(K, D), kv, kv, torch.zeros(1, dtype=torch.int64)),
         ["rgb", "anchor_embedding", "past_key", "past_value", "position"],
         ["anchor_logits", "anchor_index", "fine_pose", "fine_logvar", "track_pose", "track_logvar",
          "present_key", "present_value"], "frame_step.onnx",
         {"anchor_embedding": {0: "K"}, "anchor_logits": {0: "K"}}),
    ]
    for module, args, names_in, names_out, fname, axes in graphs:
        torch.onnx.export(module.eval(), args, str(out / fname), input_names=names_in, output_names=names_out,
                          dynamic_axes=axes, dynamo=False, opset_version=17)
        m = onnx.load(str(out / fname))
        for k, v in meta.items():
            m.metadata_props.add(key=k, value=v)
        onnx.save(m, str(out / fname))
    return out


def write_case(root: Path, bundle: PriorBundle, n: int = 24, size: int = 48, seed: int = 0, name: str = "case_0000") -> Path:
    """A dataset case in the docs/architecture.md format: random frames, a camera moving down the trachea."""
    from gabl_core.geometry import look_at
    rng = np.random.default_rng(seed)
    case = root / name
    case.mkdir(parents=True)
    z = np.linspace(5, 55, n)
    eye = np.stack([np.zeros(n), np.zeros(n), z], 1)
    poses = look_at(eye, eye + [0, 0, 5.0])
    np.save(case / "rgb.npy", rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8))
    np.save(case / "depth.npy", rng.uniform(1, 50, (n, DEPTH, DEPTH)).astype(np.float16))
    np.save(case / "poses.npy", poses)
    np.save(case / "branch.npy", bundle.tree.nearest_branch(eye).astype(np.int64))
    bundle.save(case / "prior.npz")
    meta = {"version": 1, "intrinsics": Intrinsics.snrlab().scaled(size).to_dict(), "fps": 30, "num_frames": n,
            "seed": seed, "airway": {"name": "y", "sha256": "0", "kind": "procedural", "path": ""},
            "depth_size": [DEPTH, DEPTH], "stamps_ns": 0, "appearance": {}}
    (case / "meta.json").write_text(json.dumps(meta))
    return case
