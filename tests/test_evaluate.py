"""`gabl evaluate` on tiny cases in the dataset format, and on a recorded bag."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import runtime_fixtures as fx  # noqa: E402

from gabl_core.cli import main as gabl  # noqa: E402
from gabl_core.geometry import make_pose  # noqa: E402
from gabl_core.runtime import Localizer, prepare_image  # noqa: E402


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return fx.export_tiny_model(tmp_path_factory.mktemp("model") / "tiny")


@pytest.fixture(scope="module")
def dataset(model_dir, tmp_path_factory):
    """Two cases whose ground truth is the model's own detections shifted by 3 mm and 7 mm (camera x)."""
    root = tmp_path_factory.mktemp("data")
    bundle = fx.make_bundle()
    for i, shift in enumerate((3.0, 7.0)):
        case = fx.write_case(root, bundle, n=20, seed=i, name=f"case_{i:04d}")
        loc = Localizer(model_dir, bundle.__class__.load(case / "prior.npz"))
        rgb = np.load(case / "rgb.npy")
        det = np.stack([loc.step(prepare_image(f, loc.input_size)).T_detect for f in rgb])
        np.save(case / "poses.npy", det @ make_pose(np.eye(3), [shift, 0, 0]))
        np.save(case / "branch.npy", bundle.tree.nearest_branch(det[:, :3, 3]))
    (root / ".case_0002.partial").mkdir()   # an unfinished case is not evaluated
    return root


def last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_evaluate_table_json_and_plots(model_dir, dataset, tmp_path, capsys):
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--json",
                 "--plots", str(tmp_path / "plots")]) == 0
    out = capsys.readouterr().out
    assert "ATE_trans" in out and "SR-10" in out and "branch_acc" in out and "case_0001" in out
    rows = {(r["case"], r["estimate"]): r for r in last_json(out)["rows"]}
    assert set(rows) == {(c, e) for c in ("case_0000", "case_0001", "mean") for e in ("fused", "detect", "detect-argmax", "track",
                                                                                 "carina")}
    a, b, m = rows["case_0000", "detect"], rows["case_0001", "detect"], rows["mean", "detect"]
    assert a["ATE_trans"] == pytest.approx(3.0) and a["SR-5"] == 100.0 and a["SR-10"] == 100.0
    assert b["ATE_trans"] == pytest.approx(7.0) and b["SR-5"] == 0.0 and b["SR-10"] == 100.0
    assert m["frames"] == 40 and m["ATE_trans"] == pytest.approx(5.0) and m["SR-5"] == 50.0
    assert a["ATE_rot"] == pytest.approx(0.0, abs=1e-4)
    assert rows["case_0000", "fused"]["fps"] > 0 and 0 <= rows["mean", "fused"]["track_%"] <= 100
    # the model-free reference: a constant pose at the carina
    from gabl_core.prior.bundle import PriorBundle
    T = np.load(dataset / "case_0000" / "poses.npy")
    carina = np.linalg.inv(PriorBundle.load(dataset / "case_0000" / "prior.npz").canonical_from_ct)[:3, 3]
    assert rows["case_0000", "carina"]["ATE_trans"] == pytest.approx(np.linalg.norm(T[:, :3, 3] - carina, axis=1).mean())
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "case_0000_error.png", "case_0000_trajectory.png", "case_0001_error.png", "case_0001_trajectory.png"]


def test_evaluate_without_the_anchor_filter_detects_on_the_argmax(model_dir, dataset, capsys):
    """--no-anchor-filter --photometric-weight 0 is the paper's detector: the model's argmax anchor."""
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--no-anchor-filter",
                 "--photometric-weight", "0", "--json"]) == 0
    result = last_json(capsys.readouterr().out)
    assert result["anchor_filter"]["enabled"] is False and result["photometric"]["weight"] == 0
    rows = {(r["case"], r["estimate"]): r for r in result["rows"]}
    for case in ("case_0000", "case_0001", "mean"):
        assert rows[case, "detect"]["ATE_trans"] == rows[case, "detect-argmax"]["ATE_trans"]
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--filter-sigma-mm", "0"]) == 2
    assert "sigma_mm must be a finite number > 0" in capsys.readouterr().err
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--frames", "2",
                 "--no-photometric-roll", "--json"]) == 0
    result = last_json(capsys.readouterr().out)
    assert result["photometric"]["weight"] == 2.0 and result["photometric"]["roll"] is False
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--photometric-weight", "-1"]) == 2
    assert "weight must be a finite number >= 0" in capsys.readouterr().err
    runs = {}
    for flag in ("--no-roll-filter", "--roll-filter"):
        assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--frames", "6", flag,
                     "--roll-sharpness", "0.5", "--no-roll-odometry", "--json"]) == 0
        runs[flag] = last_json(capsys.readouterr().out)
    conf = runs["--roll-filter"]["roll_filter"]
    assert conf["enabled"] is True and conf["sharpness"] == 0.5 and conf["odometry"] is False
    # it reaches the Localizer: the detected rotation changes, the position does not
    det = {f: {r["case"]: r for r in run["rows"] if r["estimate"] == "detect"} for f, run in runs.items()}
    assert det["--roll-filter"]["mean"]["ATE_trans"] == det["--no-roll-filter"]["mean"]["ATE_trans"]
    assert det["--roll-filter"]["mean"]["ATE_rot"] != det["--no-roll-filter"]["mean"]["ATE_rot"]
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--roll-diffusion-deg", "0"]) == 2
    assert "diffusion_deg must be a finite number > 0" in capsys.readouterr().err
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--roll-filter",
                 "--no-photometric-roll"]) == 2
    assert "--roll-filter filters the photometric match's roll, which is off here" in capsys.readouterr().err


def test_evaluate_one_case_and_frame_limit(model_dir, dataset, capsys):
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset / "case_0001"), "--frames", "5",
                 "--json"]) == 0
    rows = last_json(capsys.readouterr().out)["rows"]
    assert {r["case"] for r in rows} == {"case_0001", "mean"} and rows[0]["frames"] == 5


def test_evaluate_errors_are_one_line(model_dir, dataset, tmp_path, capsys):
    assert gabl(["evaluate", "--model", str(tmp_path / "none"), "--data", str(dataset)]) == 2
    assert "does not exist. Fix:" in capsys.readouterr().err
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(tmp_path)]) == 2
    assert "holds no case" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "meta.json").write_text("{}")
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(bad)]) == 2
    assert "lacks rgb.npy" in capsys.readouterr().err


def test_evaluate_bag_matches_by_stamp(tmp_path, capsys):
    from bags.io import BagWriter
    gt = [make_pose(np.eye(3), [0, 0, 10.0 + i]) for i in range(10)]
    with BagWriter(tmp_path / "rec") as bag:
        for i, T in enumerate(gt):
            stamp = 1_000_000_000 + i * 33_333_333
            bag.write_pose("/bronchoscope/pose_gt", stamp, T)
            if i != 4:   # one frame without an output
                bag.write_pose("/bronchoscope/pose", stamp + 1000, T @ make_pose(np.eye(3), [0, 0, 2.0 if i < 5 else 6.0]))
                bag.write_pose("/bronchoscope/pose", stamp, T @ make_pose(np.eye(3), [0, 0, 2.0 if i < 5 else 6.0]))
    assert gabl(["evaluate", "--bag", str(tmp_path / "rec"), "--json"]) == 0
    row = last_json(capsys.readouterr().out)["rows"][0]
    assert row["frames"] == 9 and row["coverage_%"] == pytest.approx(90.0)
    assert row["ATE_trans"] == pytest.approx((4 * 2 + 5 * 6) / 9, rel=1e-4) and row["SR-5"] == pytest.approx(400 / 9)
    assert gabl(["evaluate", "--bag", str(tmp_path / "rec"), "--gt-topic", "/nope"]) == 2
    assert "no topic /nope" in capsys.readouterr().err


def test_evaluate_oracle_row_retrieves_the_anchor_whose_depth_the_frame_shows(model_dir, tmp_path, capsys):
    """--oracle: frames whose depth maps are anchors' own are localized at those anchors (ATE 0); random
    depth maps are not."""
    bundle = fx.make_bundle()
    case = fx.write_case(tmp_path, bundle, n=6)
    picks = np.array([0, 5, 2, 11, 7, 3])
    depth = bundle.anchor_depths[picks].copy()
    depth[3:] = np.random.default_rng(1).uniform(5, 50, depth[3:].shape)   # the last three match no anchor
    np.save(case / "depth.npy", depth.astype(np.float16))
    np.save(case / "poses.npy", bundle.anchor_poses[picks])
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(case), "--oracle", "--frames", "3", "--json"]) == 0
    rows = {(r["case"], r["estimate"]): r for r in last_json(capsys.readouterr().out)["rows"]}
    assert rows["case_0000", "depth-oracle"]["ATE_trans"] == pytest.approx(0.0, abs=1e-6)
    assert rows["case_0000", "depth-oracle"]["ATE_rot"] < 360 / 64
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(case), "--oracle", "--json"]) == 0
    last = last_json(capsys.readouterr().out)["rows"][-1]
    assert last["estimate"] == "depth-oracle" and last["case"] == "mean" and last["ATE_trans"] > 1.0
    (case / "depth.npy").unlink()
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(case), "--oracle"]) == 2
    err = capsys.readouterr().err
    assert "--oracle needs" in err and "depth.npy" in err and "gabl simulate" in err


def test_evaluate_damaged_cases_and_plots_are_checked_first(model_dir, dataset, tmp_path, capsys):
    """The case files are read as train reads them (training.data.read_frames): a NaN ground-truth pose is
    named, not evaluated to nan; --plots naming a file is refused before the first case runs."""
    import shutil
    case = tmp_path / "data" / "case_0000"
    shutil.copytree(dataset / "case_0000", case)
    poses = np.load(case / "poses.npy")
    poses[3, 1, 1] = np.nan
    np.save(case / "poses.npy", poses)
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(case), "--json"]) == 2
    assert "non-finite ground-truth pose (NaN or inf) at frame 3" in capsys.readouterr().err
    (case / "rgb.npy").write_bytes((case / "rgb.npy").read_bytes()[:200])
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(case)]) == 2
    assert "unreadable array rgb.npy" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert gabl(["evaluate", "--model", str(model_dir), "--data", str(dataset), "--plots", str(tmp_path / "afile")]) == 2
    captured = capsys.readouterr()
    assert "--plots" in captured.err and "is a file" in captured.err and "case_0000" not in captured.out


def test_evaluate_model_naming_a_file_says_so(dataset, tmp_path, capsys):
    (tmp_path / "checkpoint.pt").write_bytes(b"weights")
    assert gabl(["evaluate", "--model", str(tmp_path / "checkpoint.pt"), "--data", str(dataset)]) == 2
    err = capsys.readouterr().err
    assert "is a file, not a folder" in err and "does not exist" not in err and "gabl export" in err
