"""Depth match gate (docs/results/selection_val2.md, eighteenth session): a `gabl train-depth` network's depth
matched against 9-view priors (the minimum over each centre's views), filtered over the anchor tree with
logits -d2 / tau; prints the anchor centre's error against the true camera centre, per case and pooled.
    python scripts/probes/depth_gate.py SET[,SET...] CHECKPOINT TAU[,TAU...]
"""
import sys, numpy as np, torch
from pathlib import Path
from training.train_depth import load_net
from gabl_core.model.depth_conf import depth_target
from gabl_core.prior.bundle import PriorBundle
from gabl_core.runtime.anchor_filter import AnchorFilter, AnchorFilterConfig
from gabl_core.runtime.depth_match import DepthMatch
torch.set_num_threads(2)
net = load_net(sys.argv[2])
taus = [float(t) for t in sys.argv[3].split(",")]
res = {t: [] for t in ["single"] + taus}; derr = []
for d in sys.argv[1].split(","):
  for case in sorted(Path(d).glob("case_*")):
    b = PriorBundle.load(case / "prior.npz")
    rgb = np.load(case / "rgb.npy"); t_gt = np.load(case / "poses.npy")[:, :3, 3]
    with torch.no_grad():
        out = torch.cat([net(torch.from_numpy(rgb[s:s+64]).permute(0, 3, 1, 2).float() / 255) for s in range(0, len(rgb), 64)])[:, 0].numpy()
    derr.append(np.abs(out - depth_target(np.load(case / "depth.npy").astype(np.float32), net.conf)).mean())
    d2 = DepthMatch(b.anchor_depths, b.intrinsics).distances_log(out)[0]
    V, K = b.view_sets, b.anchors_per_view
    d2 = d2.reshape(len(d2), V, K).min(1)
    P, edges = b.anchor_positions[:K], b.anchor_edges[:K - 1]
    err = lambda k: np.linalg.norm(P[k] - t_gt, axis=1)
    res["single"].append(err(d2.argmin(1)))
    for tau in taus:
        f = AnchorFilter(P, edges, AnchorFilterConfig())
        res[tau].append(err(np.array([f.update(-d2[i] / tau) for i in range(len(d2))])))
    print(Path(d).name, case.name, f"depth L1 {derr[-1]:.3f}", " ".join(f"{k}: {np.mean(v[-1]):.1f} mm / {100*np.mean(v[-1]<10):.0f}%" for k, v in res.items()), flush=True)
print(f"mean depth L1 (log(1 + d / 10 mm)): {np.mean(derr):.4f}")
for k, v in res.items():
    e = np.concatenate(v); print(f"pooled tau={k}: mean {e.mean():.2f} mm, SR-5 {100*np.mean(e<5):.1f}%, SR-10 {100*np.mean(e<10):.1f}%")
