"""The paper's ablation study (Table 2) at one training budget: the full model and each switch off.

    python -m training.ablate --data data/train --eval data/eval_procedural --steps 300 --out data/ablations
    python -m training.ablate --data data/train_all --eval data/eval_procedural_60s --eval data/eval_real_60s \
        --steps 400 --out data/ablations_ft -- --init data/runs/rt_skip2/checkpoint.pt --skip-rgb --lr 2e-4

Each variant is trained with the same data, seed and steps (`gabl train`), exported (`gabl export`)
and evaluated on the same held-out cases (`gabl evaluate --json`, every --eval set); the table of fused
mean rows is printed and written to OUT/ablations.md. Arguments after `--` go to every `gabl train`:
with `--init CKPT` every variant starts from the same trained weights, with its component switched off
(a fine-tuning ablation; its switched-off head's weights are dropped). Variants run one after another
(each uses both cores). Each run records how it was trained (OUT/<variant>/ablate.json) and each evaluation
is kept (OUT/<variant>_eval_<set>.json): a second call makes the table from them, and refuses a run made
with other settings (--retrain trains again; --reevaluate evaluates again, e.g. after a runtime change).
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

from gabl_core.errors import GablError
from gabl_core.fileio import atomic_path
from gabl_core.report import emit, table

VARIANTS: dict[str, list[str]] = {
    "full": [],
    "w/o GCN (linear, no tree)": ["--no-gcn"],
    "w/o regressor": ["--no-regressor"],
    "w/o tracker": ["--no-tracker"],
    "w/o matcher": ["--no-matcher"],
}
# Short keys for --only (a name may hold a comma: "w/o GCN (linear, no tree)"); the tables keep the names.
KEYS = {"full": "full", "no-gcn": "w/o GCN (linear, no tree)", "no-regressor": "w/o regressor",
        "no-tracker": "w/o tracker", "no-matcher": "w/o matcher"}
METRICS = ("ATE_trans", "ATE_rot", "axis_err", "SR-5", "SR-10", "branch_acc")


def _gabl(*args: str) -> str:
    r = subprocess.run([sys.executable, "-m", "gabl_core.cli", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise GablError(f"`gabl {' '.join(args)}` failed: {r.stderr.strip()[-500:]}", "see the message above")
    return r.stdout


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_")


# `gabl train` options this command sets itself: they may not follow `--`.
OWN_TRAIN_OPTIONS = ("preset", "data", "out", "steps", "seed", "checkpoint_every", "resume", "overwrite",
                     "no_progress")


def parse_only(text: str) -> list[str]:
    """--only: comma-separated keys (KEYS) or names, a name's own commas included -> variant names."""
    words = sorted([*KEYS, *VARIANTS], key=len, reverse=True)   # the longest first: a name before its prefix
    names, rest = [], text.strip()
    while rest:
        word = next((w for w in words if rest.startswith(w) and rest[len(w):].lstrip()[:1] in ("", ",")), None)
        if word is None:
            raise GablError(f"unknown variant '{rest.split(',')[0].strip()}' in --only",
                            f"--only takes keys {', '.join(KEYS)} (or the names {list(VARIANTS)}), comma-separated")
        names.append(KEYS.get(word, word))
        rest = rest[len(word):].lstrip().removeprefix(",").lstrip()
    return list(dict.fromkeys(names))


def check_train_args(train_args: list[str]) -> None:
    """Refuse arguments after `--` that `gabl train` does not take, or that would override this command's
    own settings or ablation switches (argparse abbreviations included)."""
    from .train import build_parser
    p = build_parser("gabl train (after --)")
    for action in p._actions:
        action.required, action.default = False, argparse.SUPPRESS
    given = vars(p.parse_args(train_args))   # unknown options: argparse's own error, exit 2
    own = sorted(k for k in given if k in OWN_TRAIN_OPTIONS or k.startswith("no_"))
    if own:
        raise GablError(f"{', '.join('--' + k.replace('_', '-') for k in own)} after `--` would override what "
                        "this command sets for every variant", "pass --steps/--seed/--preset/--data/--out to "
                        "this command itself, and leave the ablation switches to it")


def run_variant(name: str, flags: list[str], a: argparse.Namespace) -> list[dict]:
    """-> one row per --eval set (in order): the fused mean metrics, and the training's minutes (log.csv)."""
    slug = _slug(name)
    run, model = a.out / slug, a.out / f"{slug}_onnx"
    # How this variant is trained: a run or export made otherwise is not reused.
    how = {"preset": a.preset, "data": str(a.data), "steps": a.steps, "seed": a.seed,
           "train_args": a.train_args, "flags": flags}
    manifest = run / "ablate.json"
    if not a.retrain and manifest.is_file() and json.loads(manifest.read_text()) != how:
        raise GablError(f"{run} was trained with other settings ({manifest})",
                        "pass --retrain to train it again, or choose another --out")
    exported = False
    if a.retrain or not manifest.is_file() or not (model / "frame_step.onnx").is_file():
        if a.retrain or not manifest.is_file() or not (run / "checkpoint.pt").is_file():
            # --overwrite: a run there is one made otherwise (--retrain) or not recorded in ablate.json
            _gabl("train", "--preset", a.preset, "--data", str(a.data), "--out", str(run), "--steps", str(a.steps),
                  "--seed", str(a.seed), "--no-progress", "--overwrite", "--checkpoint-every", str(a.steps), *a.train_args, *flags)
            with atomic_path(manifest) as tmp:
                tmp.write_text(json.dumps(how, indent=1))
        _gabl("export", str(run / "checkpoint.pt"), "--out", str(model))
        exported = True
    try:
        with open(run / "log.csv") as f:
            minutes = float(list(csv.DictReader(f))[-1]["elapsed_s"]) / 60
    except (OSError, IndexError, KeyError, ValueError):
        raise GablError(f"{run}/log.csv is missing or empty", "pass --retrain to train the variant again") from None
    rows = []
    for ev in a.eval:
        # The whole `gabl evaluate --json` result is kept beside the export (per case, every estimate).
        result = a.out / f"{slug}_eval_{_slug(str(ev))}.json"
        stale = (exported or a.reevaluate or not result.is_file()
                 or json.loads(result.read_text()).get("data") != str(ev))
        if stale:
            out = _gabl("evaluate", "--model", str(model), "--data", str(ev), "--json").strip().splitlines()[-1]
            with atomic_path(result) as tmp:
                tmp.write_text(out)
        fused = next(r for r in json.loads(result.read_text())["rows"]
                     if r["case"] == "mean" and r["estimate"] == "fused")
        rows.append({"variant": name, "eval": str(ev), **{k: fused[k] for k in METRICS}, "train_min": minutes})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.ablate", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="training dataset (gabl simulate)")
    p.add_argument("--eval", type=Path, required=True, action="append",
                   help="held-out cases (gabl simulate); repeat for several sets")
    p.add_argument("--out", type=Path, required=True, help="folder for runs, exports and ablations.md")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--preset", default="realtime")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", default=None,
                   help=f"comma-separated variants, by key ({', '.join(KEYS)}) or name (default: all)")
    p.add_argument("--retrain", action="store_true", help="train, export and evaluate again even where results exist")
    p.add_argument("--reevaluate", action="store_true",
                   help="evaluate the exports again (e.g. after a runtime change) even where results exist")
    p.add_argument("--json", action="store_true")
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    a = p.parse_args(argv[:split])
    a.train_args = argv[split + 1:]
    names = list(VARIANTS) if a.only is None else parse_only(a.only)
    check_train_args(a.train_args)
    for ev in a.eval:
        if not ev.is_dir():
            raise GablError(f"--eval {ev} is not a folder", "pass cases written by `gabl simulate`")
    per_variant = [run_variant(n, VARIANTS[n], a) for n in names]
    rows = [v[i] for i in range(len(a.eval)) for v in per_variant]     # grouped by eval set
    extra = f", train args: {' '.join(a.train_args)}" if a.train_args else ""
    text = table(rows, title=f"ablations: {a.preset}, {a.steps} steps each, seed {a.seed}, trained on {a.data}"
                             f"{extra} (fused mean; mm, deg, %; train_min: the training's wall time)")
    with atomic_path(a.out / "ablations.md") as tmp:
        tmp.write_text("```\n" + text + "\n```\n")
    emit({"rows": rows, "steps": a.steps, "preset": a.preset, "train_args": a.train_args}, text, a.json)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except GablError as e:
        print(f"ablate: error: {e}", file=sys.stderr)
        sys.exit(2)
