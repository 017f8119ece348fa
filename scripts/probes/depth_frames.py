"""Probe: frames of one case beside their true depth and the depth networks' (one row per network).

    python scripts/probes/depth_frames.py CASE OUT.png FRAME[,FRAME...] NET.onnx[,NET.onnx...]

CASE: a `gabl simulate` case folder; NET: `depth_net.onnx` files of `gabl train-depth`. Each panel's title is
its L1 error in log(1 + d / 10 mm), the networks' training target.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.model.depth_conf import depth_target  # noqa: E402
from training.data import read_array  # noqa: E402

from depth_bias import net_names  # noqa: E402  (this folder: the same labels for the networks)


def main(case: str, out: str, frames: str, nets: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import onnxruntime as ort
    case_dir = Path(case)
    rgb, depth = read_array(case_dir, "rgb.npy", mmap=True), read_array(case_dir, "depth.npy", mmap=True)
    frames_i = [int(f) for f in frames.split(",")]
    paths = nets.split(",")
    sessions = [ort.InferenceSession(p, providers=["CPUExecutionProvider"]) for p in paths]
    fig, ax = plt.subplots(2 + len(paths), len(frames_i), figsize=(2.6 * len(frames_i), 2.6 * (2 + len(paths))),
                           squeeze=False)
    for j, t in enumerate(frames_i):
        x = (np.asarray(rgb[t], np.float32) / 255).transpose(2, 0, 1)[None]
        truth = depth_target(np.asarray(depth[t], np.float32))
        ax[0, j].imshow(rgb[t])
        ax[0, j].set_title(f"frame {t}")
        ax[1, j].imshow(truth, vmin=0, vmax=3)
        ax[1, j].set_title("true depth")
        for i, (name, s) in enumerate(zip(net_names(paths), sessions)):
            pred = s.run(None, {"rgb": x})[0][0, 0]
            ax[2 + i, j].imshow(pred, vmin=0, vmax=3)
            ax[2 + i, j].set_title(f"{name}: L1 {np.abs(pred - truth).mean():.3f}", fontsize=8)
    for a in ax.flat:
        a.axis("off")
    fig.tight_layout()
    fig.savefig(out, dpi=60)
    print(f"wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    main(*sys.argv[1:])
