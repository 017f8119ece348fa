"""`gabl bench train`: seconds per training step of a preset at each precision (`gabl train
--precision`), measured in one run on the same batch, and how far the bf16 step's losses and
gradients are from the fp32 step's on the same weights.

One procedural case is simulated into a temporary folder (a 512-anchor prior, rendered), so the batch
has the shapes, and the step the cost, of a real one: 2 clips x 64 frames and all anchor depth maps.
"""
from __future__ import annotations

import argparse
import copy
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from gabl_core.errors import GablError
from gabl_core.model.presets import ModelConf


@dataclass(frozen=True)
class BenchConf:
    steps: int = 6             # timed full steps (batch, forward, backward, optimiser) per precision
    warmup: int = 2            # untimed steps first (allocation, oneDNN kernel selection)
    clips: int = 2             # clips per step, as `gabl train --batch`
    clip_len: int = 64         # frames per clip, as `gabl train --clip-len`
    threads: int = 0           # torch CPU threads (0: torch's default, all cores)


def _case(preset: ModelConf, tmp: Path, frames: int) -> Path:
    """One simulated procedural case (seed 0) at the preset's input size, its prior at the preset's depth
    size -> its folder. simulate_case builds a prior at the default depth size (64, the realtime and paper
    presets'), so the prior is built here and handed to it as the case's prior file."""
    from gabl_core.sim.dataset import CaseSpec, SimConf, case_prior, load_case_airway, simulate_case
    spec = CaseSpec(index=0, seed=0, frames=frames, airway_seed=0)
    ds = preset.depth_size
    prior_path = tmp / "prior.npz"
    case_prior(spec, *load_case_airway(spec), depth_size=(ds, ds)).save(prior_path)
    return simulate_case(replace(spec, prior=str(prior_path)), tmp / "case_0000", SimConf(size=preset.input_size))


def _grads(model) -> "torch.Tensor":
    import torch
    return torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])


def bench_preset(name: str, conf: BenchConf, tmp: Path, precisions: tuple[str, ...]) -> list[dict]:
    """-> one row per precision: s/step, frames/s, speed-up over the first precision, and the
    total loss and gradient agreement of one step from the same weights on the same batch."""
    import torch

    from gabl_core.model.gabl import GABL
    from gabl_core.model.presets import get_preset

    from .data import Case, ClipConf, make_batch
    from .train import batch_to_torch, train_step_module

    mc = get_preset(name, skip_rgb=True)
    clip = ClipConf(clip_len=conf.clip_len, clips_per_batch=conf.clips)
    t0 = time.perf_counter()
    case = Case(_case(mc, tmp, conf.clip_len + 16), mc, clip)
    print(f"simulated one '{name}' case ({len(case.prior.anchor_poses)} anchors) in {time.perf_counter() - t0:.1f} s", flush=True)
    torch.manual_seed(0)
    base = GABL(mc)
    batch = batch_to_torch(make_batch([case], np.random.default_rng(0), mc, clip), "cpu")
    keep = torch.zeros(batch["rgb"].shape[:2], dtype=torch.bool)
    rows, ref = [], None
    for precision in precisions:
        model = copy.deepcopy(base).train()
        step = train_step_module(model, precision)
        losses = step(batch, keep, torch.Generator().manual_seed(0), 1.0)
        losses["total"].backward()
        total, grads = float(losses["total"]), _grads(model)
        optim = torch.optim.AdamW(model.parameters(), lr=1e-4)
        times = []
        for i in range(conf.warmup + conf.steps):
            t = time.perf_counter()
            b = batch_to_torch(make_batch([case], np.random.default_rng(i + 1), mc, clip), "cpu")
            out = step(b, keep, torch.Generator().manual_seed(i + 1), 1.0)
            optim.zero_grad(set_to_none=True)
            out["total"].backward()
            optim.step()
            if i >= conf.warmup:
                times.append(time.perf_counter() - t)
        s = float(np.median(times))
        row = {"preset": name, "precision": precision, "steps": len(times), "s_per_step": s,
               "frames_per_s": conf.clips * conf.clip_len / s, "total_loss": total}
        if ref is None:
            ref = row | {"grads": grads}
            row.update(speedup=1.0, loss_rel_diff=0.0, grad_cosine=1.0)
        else:
            row.update(speedup=ref["s_per_step"] / s, loss_rel_diff=abs(total - ref["total_loss"]) / abs(ref["total_loss"]),
                       grad_cosine=float(torch.nn.functional.cosine_similarity(grads.double(), ref["grads"].double(), dim=0)))
        rows.append(row)
        print(f"{name} {precision}: {s:.3f} s/step", flush=True)
    return rows


def main(argv: list[str], prog: str = "gabl bench train") -> int:
    import torch

    from .train import PRECISIONS
    d = BenchConf()
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", default="realtime", help="comma-separated presets (default: realtime, the shipped one)")
    p.add_argument("--precisions", default=",".join(PRECISIONS), help="the first is the reference (default fp32,bf16)")
    p.add_argument("--steps", type=int, default=d.steps, help=f"timed steps per precision (default {d.steps})")
    p.add_argument("--warmup", type=int, default=d.warmup)
    p.add_argument("--batch", type=int, default=d.clips, help=f"clips per step (default {d.clips})")
    p.add_argument("--clip-len", type=int, default=d.clip_len)
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (0: torch's default)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if min(a.steps, a.batch, a.clip_len) < 1 or a.warmup < 0 or a.threads < 0:
        raise GablError("--steps, --batch and --clip-len must be >= 1, --warmup and --threads >= 0", "pass positive numbers")
    from gabl_core.model.presets import PRESETS
    presets = [s for s in a.presets.split(",") if s]
    precisions = tuple(s for s in a.precisions.split(",") if s)
    if unknown := [s for s in presets if s not in PRESETS]:
        raise GablError(f"unknown preset(s) {', '.join(unknown)}", f"choose from {', '.join(PRESETS)}")
    if not precisions or (unknown := [s for s in precisions if s not in PRECISIONS]):
        raise GablError(f"unknown precision(s) {', '.join(unknown) if precisions else '(none)'}",
                        f"choose from {', '.join(PRECISIONS)}")
    if a.threads:
        torch.set_num_threads(a.threads)
    conf = BenchConf(steps=a.steps, warmup=a.warmup, clips=a.batch, clip_len=a.clip_len, threads=torch.get_num_threads())
    rows = []
    with tempfile.TemporaryDirectory(prefix="gabl-bench-train-") as tmp:
        for i, preset in enumerate(presets):
            (Path(tmp) / str(i)).mkdir()
            rows += bench_preset(preset, conf, Path(tmp) / str(i), precisions)
    from gabl_core.report import emit, table
    text = table(rows, title=f"training step (batch, forward, backward, AdamW), {conf.clips} clips x {conf.clip_len} frames, "
                              f"{conf.threads} torch threads; loss and gradients: one step from the same weights and batch, "
                              f"against {precisions[0]}")
    emit({"conf": asdict(conf), "rows": rows}, text, a.json)
    return 0
