"""Probe: where the depth networks are biased, and how often each data set shows long views.

    python scripts/probes/depth_bias.py NET.onnx[,NET.onnx...] SET[,SET...] [TRAIN_SET,...]

For each case of each SET (a `gabl simulate` folder): each network's mean signed error (bias) and L1 in
log(1 + d / 10 mm) over the first 5 s (frames 0-149, the trachea in a procedure from the top) and over
frames 900-1049, every 5th frame. Then, for every SET and TRAIN_SET (first 30 cases, every 10th frame), the
share of frames whose 95th-percentile depth is beyond 35 and 45 mm (looking down a long airway).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gabl_core.model.depth_conf import depth_target  # noqa: E402
from training.data import find_cases, read_array  # noqa: E402

WINDOWS = ((0, 150), (900, 1050))


def net_names(nets: list[str]) -> list[str]:
    """The networks' labels: their folders (run2, run4, ...), or their whole paths where two share one."""
    names = [Path(n).parent.name for n in nets]
    return names if len(set(names)) == len(names) else nets


def bias(nets: list[str], sets: list[str]) -> None:
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    names = net_names(nets)
    sessions = {k: ort.InferenceSession(n, so, providers=["CPUExecutionProvider"]) for k, n in zip(names, nets)}
    for s in sets:
        for case in find_cases(Path(s)):
            rgb, dep = read_array(case, "rgb.npy", mmap=True), read_array(case, "depth.npy", mmap=True)
            row = []
            for name, sess in sessions.items():
                for lo, hi in WINDOWS:
                    x = (np.asarray(rgb[lo:hi:5], np.float32) / 255).transpose(0, 3, 1, 2)
                    if not len(x):
                        continue
                    p = np.concatenate([sess.run(None, {"rgb": x[i:i + 1]})[0][:, 0] for i in range(len(x))])
                    t = depth_target(np.asarray(dep[lo:hi:5], np.float32))
                    row.append(f"{name} frames {lo}-{hi - 1}: bias {np.mean(p - t):+.3f} L1 {np.abs(p - t).mean():.3f}")
            print(f"{Path(s).name} {case.name}  " + " | ".join(row))


def long_views(sets: list[str]) -> None:
    for s in sets:
        cases = find_cases(Path(s))[:30]
        p95 = []
        for case in cases:
            d = np.asarray(read_array(case, "depth.npy", mmap=True)[::10], np.float32)
            d = d.reshape(len(d), -1)
            p95.append(np.percentile(np.where(d > 0, d, 200.0), 95, axis=1))
        p = np.concatenate(p95)
        print(f"{s}: {len(cases)} cases, frames with p95 depth > 35 mm {np.mean(p > 35) * 100:.1f}%, "
              f"> 45 mm {np.mean(p > 45) * 100:.1f}%")


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    sets = sys.argv[2].split(",")
    bias(sys.argv[1].split(","), sets)
    long_views(sets + (sys.argv[3].split(",") if len(sys.argv) == 4 else []))
