"""The `gabl` command: one entry point, one module per subcommand (imported only when used).

Each subcommand module has `main(argv: list[str], prog: str) -> int | None` and builds its own
argparse parser. A GablError anywhere is printed as one clear line, never a traceback.
"""
from __future__ import annotations

import importlib
import sys

from .errors import GablError

COMMANDS: dict[str, tuple[str, str]] = {
    "airway": ("gabl_core.airway.cli", "load, check and generate airways (masks, meshes, procedural)"),
    "prior": ("gabl_core.prior.cli", "build, inspect and draw prior bundles"),
    "simulate": ("gabl_core.sim.cli", "virtual bronchoscopy: video with exact poses, datasets, bags"),
    "train": ("training.train", "train a GABL model (torch; torchrun for several processes)"),
    "train-depth": ("training.train_depth", "train the monocular depth network of the depth match (torch)"),
    "export": ("training.export", "export a checkpoint to the two ONNX graphs"),
    "import": ("training.import_onnx", "an exported model's ONNX graphs back to a torch checkpoint (to train on)"),
    "evaluate": ("training.evaluate", "accuracy of a model on simulated cases or a recorded bag"),
    "compare": ("training.compare", "two evaluations on the same cases: the paired difference and its interval"),
    "diagnose": ("training.diagnose", "does a trained checkpoint use the images (collapse, image gain)"),
    "replay": ("bags.replay", "publish a rosbag2 MCAP with its original timing"),
    "record": ("bags.record", "record topics to a rosbag2 MCAP"),
    "demo": ("gabl_ros.demo", "the localizer on the bundled demo, end to end"),
    "bench": ("gabl_core.bench", "benchmarks that print their figures (airways, priors, simulate, model, ros, train)"),
}


def _usage() -> str:
    lines = ["usage: gabl <command> [options]   (gabl <command> --help for each)", "", "commands:"]
    lines += [f"  {name:<10} {helptext}" for name, (_, helptext) in COMMANDS.items()]
    return "\n".join(lines)


def run_module(module: str, argv: list[str], prog: str) -> int:
    """Run `module.main(argv, prog)`, turning a GablError into one line on stderr and exit code 2."""
    try:
        rc = importlib.import_module(module).main(argv, prog=prog)
    except GablError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"gabl: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
        return 2
    return run_module(COMMANDS[name][0], rest, prog=f"gabl {name}")


if __name__ == "__main__":
    sys.exit(main())
