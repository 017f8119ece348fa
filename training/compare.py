"""`gabl compare`: is one evaluation better than another on the same cases, or is it the cases' noise?

    gabl compare BASELINE CANDIDATE [--estimate fused] [--metric ATE_trans] [--json]

BASELINE and CANDIDATE are `gabl evaluate --json` results: a .json file, or a results text file whose last
JSON line is the result (as scripts/evaluate_shipped.sh and the docs/results/ files keep them). Both must hold
the same cases. Prints per case the two figures and their difference (candidate - baseline), then over the
cases: the mean difference, how many cases got better and worse, a paired bootstrap interval of the mean
difference (the cases resampled, seeded) and the two-sided sign-test p-value. A short validation set of a few
long cases moves a lot from case to case; an interval that holds 0 says the sets cannot tell the two apart.
The pooled figure of `gabl evaluate`'s mean row weighs cases by their frames; here each case counts once.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gabl_core.errors import GablError
from gabl_core.report import emit, table

# Metrics where a larger figure is better (the rest: smaller is better).
HIGHER_IS_BETTER = {"SR-5", "SR-10", "branch_acc"}


@dataclass(frozen=True)
class CompareConf:
    """Numbers of the comparison."""
    confidence: float = 0.9       # of the bootstrap interval
    resamples: int = 10_000       # bootstrap resamples of the cases
    seed: int = 0                 # the bootstrap's random stream (the same files give the same interval)


def load_result(path: Path) -> dict:
    """A `gabl evaluate --json` result from a .json file or from a text file's last JSON line."""
    if not path.is_file():
        raise GablError(f"{path}: {'a folder, not a file' if path.is_dir() else 'no such file'}", "give the output of `gabl evaluate --json` (a .json or results .txt)")
    for line in reversed(path.read_text(errors="replace").splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                result = json.loads(line)
            except json.JSONDecodeError as e:
                raise GablError(f"{path}: its last JSON line does not parse ({e.msg})",
                                "run `gabl evaluate ... --json` again; the file may be cut short") from None
            if "rows" not in result:
                raise GablError(f"{path}: its JSON has no 'rows'", "give the output of `gabl evaluate --json`")
            return result
    raise GablError(f"{path}: no JSON result in it", "run `gabl evaluate` with --json and keep its output")


def per_case(result: dict, estimate: str, metric: str, name: str) -> dict[str, float]:
    """-> {case: figure} for one estimate, the mean row left out."""
    rows = [r for r in result["rows"] if r.get("estimate") == estimate and r.get("case") != "mean"]
    if not rows:
        have = sorted({r.get("estimate") for r in result["rows"]})
        raise GablError(f"{name}: no '{estimate}' rows", f"use --estimate with one of {', '.join(map(str, have))}")
    if metric not in rows[0]:
        raise GablError(f"{name}: no '{metric}' column", f"use --metric with one of {', '.join(k for k in rows[0] if k not in ('case', 'estimate'))}")
    out = {}
    for r in rows:
        v = r[metric]
        out[r["case"]] = float("nan") if v is None else float(v)
    return out


def compare(base: dict[str, float], cand: dict[str, float], higher_is_better: bool,
            conf: CompareConf = CompareConf()) -> dict:
    """Paired comparison over the cases both hold. base, cand: {case: figure} -> the summary dict."""
    from scipy.stats import binomtest

    if set(base) != set(cand):
        only_b, only_c = sorted(set(base) - set(cand)), sorted(set(cand) - set(base))
        raise GablError(f"the two results hold other cases (only in the baseline: {only_b or 'none'}; only in the "
                        f"candidate: {only_c or 'none'})", "evaluate both on the same --data folder")
    cases = sorted(base)
    d = np.array([cand[c] - base[c] for c in cases])
    if not np.all(np.isfinite(d)):
        bad = [c for c, x in zip(cases, d) if not np.isfinite(x)]
        raise GablError(f"no finite figure for {', '.join(bad)}", "evaluate those cases again")
    gain = d if higher_is_better else -d        # > 0: the candidate is better
    better, worse = int((gain > 0).sum()), int((gain < 0).sum())
    rng = np.random.default_rng(conf.seed)
    means = d[rng.integers(0, len(d), (conf.resamples, len(d)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - conf.confidence) / 2, (1 + conf.confidence) / 2])
    p = binomtest(better, better + worse).pvalue if better + worse else 1.0
    return {"cases": cases, "baseline_figures": [base[c] for c in cases], "candidate_figures": [cand[c] for c in cases],
            "difference": d.tolist(), "mean_difference": float(d.mean()), "better": better, "worse": worse,
            "interval": [float(lo), float(hi)], "confidence": conf.confidence, "sign_test_p": float(p),
            "higher_is_better": higher_is_better}


def main(argv: list[str], prog: str = "gabl compare") -> int:
    c = CompareConf()
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("baseline", type=Path, help="`gabl evaluate --json` result (.json, or a results .txt)")
    p.add_argument("candidate", type=Path, help="the same, of the candidate, on the same cases")
    p.add_argument("--estimate", default="fused", help="which estimate's rows (default fused)")
    p.add_argument("--metric", default="ATE_trans", help="which column (default ATE_trans)")
    p.add_argument("--confidence", type=float, default=c.confidence, help=f"of the interval (default {c.confidence})")
    p.add_argument("--json", action="store_true", help="also print the result as one JSON line")
    a = p.parse_args(argv)
    if not 0 < a.confidence < 1:
        raise GablError(f"--confidence {a.confidence:g} is not between 0 and 1", "use e.g. --confidence 0.9")
    results = [load_result(x) for x in (a.baseline, a.candidate)]
    figures = [per_case(r, a.estimate, a.metric, str(x)) for r, x in zip(results, (a.baseline, a.candidate))]
    s = compare(*figures, a.metric in HIGHER_IS_BETTER, CompareConf(confidence=a.confidence))
    rows = [{"case": k, "baseline": b, "candidate": x, "difference": dd}
            for k, b, x, dd in zip(s["cases"], s["baseline_figures"], s["candidate_figures"], s["difference"])]
    word = "higher" if s["higher_is_better"] else "lower"
    lo, hi = s["interval"]
    text = (table(rows, title=f"{prog}: {a.estimate} {a.metric} ({word} is better), candidate - baseline")
            + f"\nmean difference {s['mean_difference']:+.2f} over {len(rows)} cases; better on {s['better']}, "
              f"worse on {s['worse']}; {100 * s['confidence']:.0f}% bootstrap interval [{lo:+.2f}, {hi:+.2f}]; "
              f"sign test p = {s['sign_test_p']:.3f}")
    emit({"baseline": str(a.baseline), "candidate": str(a.candidate), "estimate": a.estimate, "metric": a.metric,
          **s}, text, a.json)
    return 0
