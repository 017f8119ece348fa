"""Probe: the depth network's depth alone (docs/results/selection_val2.md, "Eighteenth session", the gate).

    python scripts/probes/depth_gate.py SET[,SET...] CHECKPOINT TAU[,TAU...]

For each case of each SET (a `gabl simulate` folder whose priors have view sets): the `gabl train-depth`
CHECKPOINT's depth of every frame, matched against every anchor (gabl_core/runtime/depth_match.py), the
minimum over each centre's views, then the anchor filter over the centres' tree with logits -d2 / TAU.
Prints the network's L1 error (log(1 + d / 10 mm)) and the anchor centre's distance to the true camera
centre: each frame alone ("single") and filtered, per case and pooled over all frames.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.model.depth_conf import depth_target  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime.anchor_filter import AnchorFilter, AnchorFilterConfig  # noqa: E402
from gabl_core.runtime.depth_match import DepthMatch  # noqa: E402
from training.data import find_cases  # noqa: E402
from training.train_depth import load_net  # noqa: E402


def predict(net, rgb: np.ndarray, batch: int = 64) -> np.ndarray:
    """rgb: [N, H, W, 3] uint8 -> [N, h, w] the network's log(1 + d / 10 mm)."""
    import torch
    with torch.no_grad():
        return torch.cat([net(torch.from_numpy(np.array(rgb[s:s + batch])).permute(0, 3, 1, 2).float() / 255)
                          for s in range(0, len(rgb), batch)])[:, 0].numpy()


def case_errors(case: Path, net, taus: list[float]) -> tuple[float, dict]:
    """-> (the network's L1 error, {"single" or tau: [N] anchor-centre errors, mm})."""
    b = PriorBundle.load(case / "prior.npz")
    rgb, t_gt = np.load(case / "rgb.npy", mmap_mode="r"), np.load(case / "poses.npy")[:, :3, 3]
    out = predict(net, rgb)
    l1 = float(np.abs(out - depth_target(np.load(case / "depth.npy"), net.conf)).mean())
    V, K = b.view_sets, b.anchors_per_view
    d2 = DepthMatch(b.anchor_depths, b.intrinsics).distances_log(out)[0].reshape(len(out), V, K).min(1)
    P = b.anchor_positions[:K]
    err = {"single": np.linalg.norm(P[d2.argmin(1)] - t_gt, axis=1)}
    for tau in taus:   # view set 0's tree: the centres' (PriorBundle.anchor_edges, set 0 first)
        f = AnchorFilter(P, b.anchor_edges[:K - 1], AnchorFilterConfig())
        err[tau] = np.linalg.norm(P[[f.update(-row / tau) for row in d2]] - t_gt, axis=1)
    return l1, err


def main(argv: list[str]) -> int:
    import torch
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    torch.set_num_threads(2)
    net, taus = load_net(Path(argv[1])), [float(t) for t in argv[2].split(",")]
    pooled, l1s = {}, []
    for data in argv[0].split(","):
        for case in find_cases(Path(data)):
            l1, err = case_errors(case, net, taus)
            l1s.append(l1)
            for k, e in err.items():
                pooled.setdefault(k, []).append(e)
            print(case.parent.name, case.name, f"depth L1 {l1:.3f}",
                  " ".join(f"{k}: {e.mean():.1f} mm / {100 * np.mean(e < 10):.0f}%" for k, e in err.items()), flush=True)
    print(f"mean depth L1 (log(1 + d / 10 mm)): {np.mean(l1s):.4f}")
    for k, v in pooled.items():
        e = np.concatenate(v)
        print(f"pooled tau={k}: mean {e.mean():.2f} mm, SR-5 {100 * np.mean(e < 5):.1f}%, SR-10 {100 * np.mean(e < 10):.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
