"""`gabl bench NAME`: each benchmark is a module with main(argv, prog) that prints a table
(and, with --json, one JSON object as its last line) through `gabl_core.report`."""
from __future__ import annotations

import sys

from .cli import run_module

BENCHES: dict[str, tuple[str, str]] = {
    "airways": ("gabl_core.airway.bench", "procedural airway statistics beside the real CT airways"),
    "priors": ("gabl_core.prior.bench", "centerline accuracy, prior build time, lumen checks on real airways"),
    "simulate": ("gabl_core.sim.bench", "rendered frames per second and lumen clearance"),
    "model": ("training.bench_model", "per-frame onnxruntime latency of the presets"),
    "train": ("training.bench_train", "seconds per training step at each precision (fp32, bf16)"),
    "ros": ("gabl_ros.bench", "publisher -> localizer node -> subscriber over real DDS"),
}


def main(argv: list[str], prog: str = "gabl bench") -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: {prog} <name> [--json] [options]\n\nbenchmarks:")
        for name, (_, helptext) in BENCHES.items():
            print(f"  {name:<10} {helptext}")
        return 0
    if argv[0] not in BENCHES:
        print(f"{prog}: unknown benchmark '{argv[0]}' (one of: {', '.join(BENCHES)})", file=sys.stderr)
        return 2
    return run_module(BENCHES[argv[0]][0], argv[1:], prog=f"{prog} {argv[0]}")
