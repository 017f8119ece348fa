"""Probe: the depth network's depth alone (docs/results/selection_val2.md, "Eighteenth session", the gate).

    python scripts/probes/depth_gate.py SET[,SET...] NETWORK TAU[,TAU...] [LAM]

NETWORK: a `gabl train-depth` checkpoint (OUT/checkpoint.pt), or its exported depth_net.onnx (a file, or a
model folder holding one: the shipped network, whose checkpoint is not kept), run as the runtime runs it.
For each case of each SET (a `gabl simulate` folder whose priors have view sets): the network's depth of every
frame, matched against every anchor (gabl_core/runtime/depth_match.py), the
minimum over each centre's views, then the anchor filter over the centres' tree with logits -d2 / TAU.
Prints the network's L1 error (log(1 + d / 10 mm)) and the anchor centre's distance to the true camera
centre: each frame alone ("single") and filtered, per case and pooled over all frames. LAM: the depth match's
offset_invariance (default 0).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.model.depth_conf import depth_target  # noqa: E402
from gabl_core.prior.bundle import PriorBundle  # noqa: E402
from gabl_core.runtime.anchor_filter import AnchorFilter, AnchorFilterConfig  # noqa: E402
from gabl_core.runtime.depth_match import DepthMatch, DepthMatchConfig  # noqa: E402
from gabl_core.runtime.onnx_model import load_depth_net  # noqa: E402
from gabl_core.runtime.preprocess import to_model_input  # noqa: E402
from training.data import find_cases  # noqa: E402
from training.train_depth import load_net  # noqa: E402


class Network:
    """NETWORK (a checkpoint, a depth_net.onnx or a model folder) -> rgb [N, H, W, 3] uint8 -> [N, h, w] the
    network's log(1 + d / 10 mm); .conf its DepthNetConf."""

    def __init__(self, path: Path, case: Path):
        self.net = self.sess = None
        if path.suffix == ".pt":
            self.net = load_net(path)
            self.conf = self.net.conf
        else:   # the sizes the cases give, so that load_depth_net checks the network takes them
            rgb, b = np.load(case / "rgb.npy", mmap_mode="r"), PriorBundle.load(case / "prior.npz")
            loaded = load_depth_net(path, rgb.shape[1:3], b.anchor_depths.shape[-2:], threads=2)
            if loaded is None:
                raise SystemExit(f"{path}: no depth_net.onnx there; pass a checkpoint.pt, a depth_net.onnx or a model folder")
            self.sess, self.conf = loaded
            self.size = rgb.shape[1:3]   # checked per case: the session was loaded for this frame size

    def __call__(self, rgb: np.ndarray, batch: int = 64) -> np.ndarray:
        if self.sess is not None:   # exported with a batch of one, as the runtime feeds it
            if rgb.shape[1:3] != self.size:
                raise SystemExit(f"frames of {rgb.shape[1:3]} px, but the network was loaded for the first case's "
                                 f"{self.size}: pass SETs simulated at one --size")
            return np.concatenate([self.sess.run(["log_depth"], {"rgb": to_model_input(np.asarray(f))})[0][:, 0]
                                   for f in rgb])
        import torch
        with torch.no_grad():
            return torch.cat([self.net(torch.from_numpy(np.array(rgb[s:s + batch])).permute(0, 3, 1, 2).float() / 255)
                              for s in range(0, len(rgb), batch)])[:, 0].numpy()


def case_errors(case: Path, net, taus: list[float], lam: float = 0.0) -> tuple[float, dict]:
    """-> (the network's L1 error, {"single" or tau: [N] anchor-centre errors, mm})."""
    b = PriorBundle.load(case / "prior.npz")
    rgb, t_gt = np.load(case / "rgb.npy", mmap_mode="r"), np.load(case / "poses.npy")[:, :3, 3]
    out = net(rgb)
    l1 = float(np.abs(out - depth_target(np.load(case / "depth.npy"), net.conf)).mean())
    V, K = b.view_sets, b.anchors_per_view
    d2 = DepthMatch(b.anchor_depths, b.intrinsics, DepthMatchConfig(offset_invariance=lam)).distances_log(out)[0].reshape(len(out), V, K).min(1)
    P = b.anchor_positions[:K]
    err = {"single": np.linalg.norm(P[d2.argmin(1)] - t_gt, axis=1)}
    for tau in taus:   # view set 0's tree: the centres' (PriorBundle.anchor_edges, set 0 first)
        f = AnchorFilter(P, b.anchor_edges[:K - 1], AnchorFilterConfig())
        err[tau] = np.linalg.norm(P[[f.update(-row / tau) for row in d2]] - t_gt, axis=1)
    return l1, err


def main(argv: list[str]) -> int:
    import torch
    if len(argv) not in (3, 4):
        print(__doc__, file=sys.stderr)
        return 2
    torch.set_num_threads(2)
    cases = [c for data in argv[0].split(",") for c in find_cases(Path(data))]
    net, taus = Network(Path(argv[1]), cases[0]), [float(t) for t in argv[2].split(",")]
    try:
        lam = float(argv[3]) if len(argv) == 4 else 0.0
    except ValueError:
        lam = float("nan")
    if not 0.0 <= lam <= 1.0:
        raise SystemExit(f"LAM {argv[3]} is not in [0, 1] (the depth match's offset_invariance)")
    pooled, l1s = {}, []
    for case in cases:
        l1, err = case_errors(case, net, taus, lam)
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
