"""`gabl compare`: the paired difference of two evaluations over the same cases, its interval and sign test;
results read from .json or from a results file's last JSON line; mismatched or malformed inputs refused."""
import json

import numpy as np
import pytest

from gabl_core.errors import GablError
from training.compare import CompareConf, compare, load_result, main


def _result(figures: dict[str, float], estimate: str = "fused", metric: str = "ATE_trans") -> dict:
    rows = [{"case": c, "estimate": estimate, "frames": 600, metric: v} for c, v in figures.items()]
    rows.append({"case": "mean", "estimate": estimate, "frames": 600 * len(figures), metric: 99.0})
    return {"rows": rows}


def test_a_uniform_gain_is_every_case_better_and_its_interval_excludes_zero():
    base = {f"case_{i:04d}": 10.0 + i for i in range(8)}
    s = compare(base, {k: v - 2.0 for k, v in base.items()}, higher_is_better=False)
    assert s["better"] == 8 and s["worse"] == 0
    assert s["mean_difference"] == pytest.approx(-2.0) and s["interval"] == pytest.approx([-2.0, -2.0])
    assert s["sign_test_p"] == pytest.approx(2 * 0.5 ** 8)


def test_noise_gives_an_interval_around_zero_and_higher_is_better_flips_the_count():
    rng = np.random.default_rng(0)
    base = {f"c{i}": float(x) for i, x in enumerate(rng.uniform(10, 30, 12))}
    noisy = {k: v + float(e) for (k, v), e in zip(base.items(), rng.normal(0, 5, 12))}
    s = compare(base, noisy, higher_is_better=False)
    lo, hi = s["interval"]
    assert lo < s["mean_difference"] < hi and lo < 0 < hi
    assert compare(base, noisy, higher_is_better=False) == s                  # seeded: the same interval again
    up = compare(base, noisy, higher_is_better=True)
    assert (up["better"], up["worse"]) == (s["worse"], s["better"])
    wide = compare(base, noisy, False, CompareConf(confidence=0.99))["interval"]
    assert wide[0] < lo and wide[1] > hi


def test_other_cases_and_missing_figures_are_refused():
    with pytest.raises(GablError, match="only in the baseline: \\['b'\\]"):
        compare({"a": 1.0, "b": 2.0}, {"a": 1.0}, higher_is_better=False)
    with pytest.raises(GablError, match="no finite figure for b"):     # evaluate writes NaN as null
        compare({"a": 1.0, "b": 2.0}, {"a": 1.0, "b": float("nan")}, higher_is_better=False)


def test_results_files_json_and_text(tmp_path, capsys):
    base, cand = _result({"a": 10.0, "b": 20.0}), _result({"a": 8.0, "b": 21.0})
    (tmp_path / "b.json").write_text(json.dumps(base))
    (tmp_path / "c.txt").write_text("# gabl evaluate ...\ncase  estimate ...\n" + json.dumps(cand) + "\n")
    assert main([str(tmp_path / "b.json"), str(tmp_path / "c.txt"), "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    s = json.loads(out[-1])
    assert s["cases"] == ["a", "b"] and s["difference"] == [-2.0, 1.0] and (s["better"], s["worse"]) == (1, 1)
    assert s["baseline"] == str(tmp_path / "b.json") and s["candidate_figures"] == [8.0, 21.0]
    assert "mean difference -0.50 over 2 cases" in "\n".join(out)
    # a rate: higher is better, so the same differences count the other way
    for f, r in (("b.json", base), ("c.txt", cand)):
        for row in r["rows"]:
            row["SR-10"] = row["ATE_trans"]
        (tmp_path / f).write_text(json.dumps(r))
    main([str(tmp_path / "b.json"), str(tmp_path / "c.txt"), "--metric", "SR-10", "--json"])
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["higher_is_better"] and (s["better"], s["worse"]) == (1, 1) and s["difference"] == [-2.0, 1.0]


def test_bad_inputs_name_the_problem(tmp_path):
    (tmp_path / "empty.txt").write_text("no json here\n")
    (tmp_path / "cut.txt").write_text('{"rows": [\n')
    (tmp_path / "ok.json").write_text(json.dumps(_result({"a": 1.0})))
    with pytest.raises(GablError, match="no such file"):
        load_result(tmp_path / "missing.json")
    with pytest.raises(GablError, match="a folder, not a file"):
        load_result(tmp_path)
    with pytest.raises(GablError, match="no JSON result"):
        load_result(tmp_path / "empty.txt")
    with pytest.raises(GablError, match="does not parse"):
        load_result(tmp_path / "cut.txt")
    ok = str(tmp_path / "ok.json")
    with pytest.raises(GablError, match="no 'detect' rows.*fused"):
        main([ok, ok, "--estimate", "detect"])
    with pytest.raises(GablError, match="no 'SR-10' column"):
        main([ok, ok, "--metric", "SR-10"])
    with pytest.raises(GablError, match="--confidence 1.5"):
        main([ok, ok, "--confidence", "1.5"])
