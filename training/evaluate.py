"""`gabl evaluate`: accuracy of an exported model on simulated cases, or of a recorded bag.

    gabl evaluate [--model DIR] --data DIR [--json] [--plots OUTDIR] [--threads 2]
    gabl evaluate --bag RECORDED.mcap [--prior prior.npz] [--json]

--data is one case or a folder of cases (docs/architecture.md, "Dataset on disk"). Each case runs
through the onnxruntime Localizer frame by frame, exactly as the ROS node does (prepare_image ->
step -> fusion -> wall alignment). Rows per case: the output ("fused"), and from the same run the paper's fusion
output before the wall alignment ("unaligned", where the alignment ran), the detector alone, the
detector on the model's own argmax anchor ("detect-argmax", the paper's detector: what the anchor filter
changes; equal to detect with --no-anchor-filter), the tracker alone (the tracker's offsets chained from
the first detection), and a model-free reference,
"carina": a constant pose at the carina looking down the trachea (what a model must beat to know anything
about where the scope is). With --oracle, one more reference, "depth-oracle": each frame's anchor retrieved
from the frame's exact depth map (training/depth_oracle.py: what single-frame geometry tells, without
learning). The mean row pools all frames.
--bag compares /bronchoscope/pose with /bronchoscope/pose_gt by header stamp (metres -> mm).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gabl_core.errors import GablError

from .data import find_cases, read_array, read_frames, require_case_files

CASE_FILES = ("meta.json", "rgb.npy", "poses.npy", "prior.npz")
COLUMNS = ("case", "estimate", "frames", "ATE_trans", "ATE_rot", "axis_err", "SR-5", "SR-10", "branch_acc", "track_%", "fps")


@dataclass
class CaseRun:
    """One case through the Localizer. Poses [N, 4, 4] mm."""
    name: str
    T_gt: np.ndarray
    T_fused: np.ndarray
    T_detect: np.ndarray
    T_detect_model: np.ndarray   # on the model's own argmax anchor (the paper's detector)
    T_track_only: np.ndarray
    tracked: np.ndarray       # [N] bool, the fusion rule chose the tracker
    branch_gt: np.ndarray     # [N] true branch ids
    seconds: float            # prepare_image + step, all frames
    bundle: object            # the case's PriorBundle
    T_oracle: np.ndarray | None = None   # the depth-oracle reference (--oracle)
    depth_active: bool = False           # the depth match ran (the model folder has its network, tau > 0)
    T_unaligned: np.ndarray | None = None   # the paper's fusion output before the wall alignment (where it ran)


def run_case(case: Path, model: Path | None, threads: int = 2, fusion=None, max_frames: int | None = None,
             oracle: bool = False, anchor_filter=None, photometric=None, roll_filter=None, depth_match=None,
             wall_align: "WallAlignConfig | None" = None, start_from_truth: bool = False) -> CaseRun:
    """Run the Localizer over one case's rgb.npy, frame by frame (and, with oracle, the depth-oracle
    reference over its depth.npy; with start_from_truth, the true first pose given by `Localizer.set_pose`
    first, as a registration at the start would)."""
    from gabl_core.prior.bundle import PriorBundle
    from gabl_core.runtime import AnchorFilterConfig, FusionConfig, Localizer, PhotometricConfig, RollFilterConfig, prepare_image
    from gabl_core.runtime.depth_match import DepthMatchConfig
    from gabl_core.runtime.wall_align import WallAlignConfig

    require_case_files(case, CASE_FILES)
    rgb, T_gt = read_frames(case)
    branch_gt = read_array(case, "branch.npy") if (case / "branch.npy").is_file() else None
    if branch_gt is not None and branch_gt.shape != (len(rgb),):
        raise GablError(f"case {case}: branch.npy is {list(branch_gt.shape)}, expected one branch id per frame "
                        f"[{len(rgb)}]", "regenerate it with `gabl simulate`")
    bundle = PriorBundle.load(case / "prior.npz")
    loc = Localizer(model, bundle, threads=threads, fusion=fusion or FusionConfig(),
                    anchor_filter=anchor_filter or AnchorFilterConfig(), photometric=photometric or PhotometricConfig(),
                    roll_filter=roll_filter or RollFilterConfig(), depth_match=depth_match or DepthMatchConfig(),
                    wall_align=wall_align or WallAlignConfig())
    if start_from_truth:
        loc.set_pose(T_gt[0])
    n = len(rgb) if max_frames is None else min(len(rgb), max_frames)
    fused, det, det_model, trk, tracked, unaligned = [], [], [], [], [], []
    seconds = 0.0
    for i in range(n):
        t0 = time.perf_counter()
        out = loc.step(prepare_image(np.asarray(rgb[i]), loc.input_size))
        seconds += time.perf_counter() - t0
        # The tracker alone: its offset (T_prev_output^-1 @ T_track) chained onto its own previous pose.
        # (T_track is the paper's fused pose before it moved on, T_fused; the output differs where the wall
        # alignment ran.)
        # On the first frame T_track is the detection, or the pose set_pose gave (start_from_truth).
        trk.append(out.T_track if i == 0 else trk[-1] @ np.linalg.solve(unaligned[-1], out.T_track))
        fused.append(out.T_ct_cam), det.append(out.T_detect), det_model.append(out.T_detect_model)
        unaligned.append(out.T_fused)
        tracked.append(out.mode == "track")
    if branch_gt is None:
        branch_gt = bundle.tree.nearest_branch(T_gt[:, :3, 3])
    return CaseRun(case.name, T_gt[:n], np.stack(fused), np.stack(det), np.stack(det_model), np.stack(trk),
                   np.asarray(tracked),
                   np.asarray(branch_gt[:n]), seconds, bundle, _oracle(case, bundle, n) if oracle else None,
                   loc.depth_match is not None, np.stack(unaligned) if loc.wall_tracker is not None else None)


def _oracle(case: Path, bundle, n: int) -> np.ndarray:
    """[n, 4, 4] depth-oracle poses from the case's depth.npy (the simulator's exact depth, one map per frame)."""
    from .depth_oracle import oracle_poses
    path = case / "depth.npy"
    if not path.is_file():
        raise GablError(f"--oracle needs {path} (the frames' exact depth maps)", "regenerate the case with `gabl simulate`")
    depth = read_array(case, "depth.npy", mmap=True)
    if depth.shape[1:] != bundle.anchor_depths.shape[1:] or len(depth) < n:
        raise GablError(f"{path} is {list(depth.shape)}; --oracle needs one map per frame at the prior's depth size "
                        f"{list(bundle.anchor_depths.shape[1:])}", "regenerate the case with `gabl simulate`")
    return oracle_poses(np.asarray(depth[:n], np.float32), bundle)


def estimates(run: CaseRun) -> dict[str, np.ndarray]:
    """name -> [N, 4, 4] poses: the four of the run, the constant carina reference (and, where they ran, the
    fused pose before the wall alignment and the depth oracle)."""
    carina = np.linalg.inv(run.bundle.canonical_from_ct)     # the canonical frame: at the carina, z distal
    out = {"fused": run.T_fused, "detect": run.T_detect, "detect-argmax": run.T_detect_model, "track": run.T_track_only,
           "carina": np.broadcast_to(carina, run.T_gt.shape)}
    if run.T_unaligned is not None:
        out["unaligned"] = run.T_unaligned
    if run.T_oracle is not None:
        out["depth-oracle"] = run.T_oracle
    return out


def case_rows(run: CaseRun) -> list[dict]:
    from gabl_core.runtime.metrics import summarize
    fps = len(run.T_gt) / max(run.seconds, 1e-9)
    rows = []
    for name, T in estimates(run).items():
        row = {"case": run.name, "estimate": name, **summarize(T, run.T_gt, run.bundle.tree, run.branch_gt)}
        if name == "fused":
            row.update({"track_%": 100.0 * float(run.tracked.mean()), "fps": fps})
        rows.append(row)
    return rows


def mean_rows(runs: list[CaseRun]) -> list[dict]:
    """Pooled over all frames of all cases (branch accuracy per case tree, frame-weighted)."""
    from gabl_core.runtime.metrics import branch_hits, summarize
    rows = []
    per_run = [estimates(r) for r in runs]
    # Only the estimates every case has ("unaligned" needs a prior with a surface, "depth-oracle" --oracle).
    for name in [n for n in per_run[0] if all(n in e for e in per_run)]:
        est = np.concatenate([e[name] for e in per_run])
        row = {"case": "mean", "estimate": name, **summarize(est, np.concatenate([r.T_gt for r in runs]))}
        hits = np.concatenate([branch_hits(e[name], r.bundle.tree, r.branch_gt) for e, r in zip(per_run, runs)])
        row["branch_acc"] = 100.0 * float(hits.mean())
        if name == "fused":
            row["track_%"] = 100.0 * float(np.concatenate([r.tracked for r in runs]).mean())
            row["fps"] = sum(len(r.T_gt) for r in runs) / max(sum(r.seconds for r in runs), 1e-9)
        rows.append(row)
    return rows


def plot_case(run: CaseRun, outdir: Path) -> list[Path]:
    """<case>_trajectory.png (front and side views over the centerline) and <case>_error.png."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gabl_core.fileio import atomic_path
    from gabl_core.runtime.metrics import rotation_errors, translation_errors

    outdir.mkdir(parents=True, exist_ok=True)
    pts = run.bundle.tree.points
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    for ax, (a, b, label) in zip(axes, ((0, 2, "front (x, z)"), (1, 2, "side (y, z)"))):
        ax.scatter(pts[:, a], pts[:, b], s=1, c="0.8", label="centerline")
        ax.plot(run.T_gt[:, a, 3], run.T_gt[:, b, 3], "k-", lw=1.5, label="ground truth")
        ax.plot(run.T_detect[:, a, 3], run.T_detect[:, b, 3], ".", ms=2, c="tab:orange", alpha=0.5, label="detect")
        ax.plot(run.T_fused[:, a, 3], run.T_fused[:, b, 3], "-", lw=1, c="tab:blue", label="fused output")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(label), ax.set_xlabel("mm"), ax.set_ylabel("mm")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(f"{run.name}: trajectory in the CT frame")
    paths = []
    with atomic_path(outdir / f"{run.name}_trajectory.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    paths.append(outdir / f"{run.name}_trajectory.png")
    plt.close(fig)

    t = np.arange(len(run.T_gt))
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for name, T, style in (("fused", run.T_fused, "-"), ("detect", run.T_detect, ":"), ("track", run.T_track_only, "--")):
        ax1.plot(t, translation_errors(T, run.T_gt), style, lw=1, label=name)
        ax2.plot(t, rotation_errors(T, run.T_gt), style, lw=1, label=name)
    for ax in (ax1, ax2):
        ax.fill_between(t, 0, 1, where=run.tracked, transform=ax.get_xaxis_transform(), color="0.9", label="tracking", zorder=0)
    ax1.axhline(5, c="0.5", lw=0.5), ax1.axhline(10, c="0.5", lw=0.5)
    ax1.set_ylabel("translation error (mm)"), ax2.set_ylabel("rotation error (deg)"), ax2.set_xlabel("frame")
    ax1.legend(loc="upper left", fontsize=8)
    fig.suptitle(f"{run.name}: error over time")
    with atomic_path(outdir / f"{run.name}_error.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    paths.append(outdir / f"{run.name}_error.png")
    plt.close(fig)
    return paths


def evaluate_bag(bag: Path, pose_topic: str, gt_topic: str, prior: Path | None = None) -> dict:
    """Poses of `pose_topic` against `gt_topic` with the same header stamp -> summary + coverage."""
    from bags.io import read_poses
    from gabl_core.runtime.metrics import summarize

    s_est, T_est = read_poses(bag, pose_topic)
    s_gt, T_gt = read_poses(bag, gt_topic)
    if len(s_gt) == 0:
        raise GablError(f"{bag} has no {gt_topic} messages", "record a bag of a case with ground truth")
    est = {int(s): T for s, T in zip(s_est, T_est)}   # a re-published stamp keeps its last pose
    matched = [i for i, s in enumerate(s_gt) if int(s) in est]
    if not matched:
        raise GablError(f"no {pose_topic} message of {bag} has the stamp of a {gt_topic} message",
                        "record the localizer's output while replaying the ground-truth bag")
    T_m = np.stack([est[int(s_gt[i])] for i in matched])
    tree = None
    if prior is not None:
        from gabl_core.prior.bundle import PriorBundle
        tree = PriorBundle.load(prior).tree
    row = {"case": bag.name, "estimate": "bag", **summarize(T_m, T_gt[matched], tree)}
    row["coverage_%"] = 100.0 * len(matched) / len(s_gt)
    if len(matched) > 1:
        span = (s_gt[matched[-1]] - s_gt[matched[0]]) * 1e-9
        row["fps"] = (len(matched) - 1) / span if span > 0 else float("nan")
    return row


def main(argv: list[str], prog: str = "gabl evaluate") -> int:
    from gabl_core.runtime.anchor_filter import AnchorFilterConfig
    from gabl_core.runtime.depth_match import DepthMatchConfig
    from gabl_core.runtime.fusion import FusionConfig
    from gabl_core.runtime.photometric import PhotometricConfig
    from gabl_core.runtime.roll_filter import RollFilterConfig
    from gabl_core.runtime.wall_align import WallAlignConfig
    d, df, dp, dr, dd = FusionConfig(), AnchorFilterConfig(), PhotometricConfig(), RollFilterConfig(), DepthMatchConfig()
    dw = WallAlignConfig()
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="a case folder, or a folder of cases (gabl simulate)")
    src.add_argument("--bag", type=Path, help="a recorded rosbag2 MCAP with the localizer's poses and ground truth")
    p.add_argument("--model", type=Path, default=None, help="exported model folder (default: the shipped realtime model)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default 2)")
    p.add_argument("--frames", type=int, default=None, help="at most this many frames per case")
    p.add_argument("--plots", type=Path, default=None, help="write per-case PNG plots into this folder")
    p.add_argument("--oracle", action="store_true",
                   help="add the depth-oracle reference: each frame's anchor retrieved from its exact depth map")
    p.add_argument("--base-mm", type=float, default=d.base_mm, help=f"fusion threshold base (default {d.base_mm})")
    p.add_argument("--slope-mm", type=float, default=d.slope_mm, help=f"fusion threshold slope per tracking step (default {d.slope_mm})")
    p.add_argument("--rot-weight", type=float, default=d.rot_weight_mm_per_deg,
                   help=f"mm per degree of rotation in the discrepancy (default {d.rot_weight_mm_per_deg})")
    p.add_argument("--no-anchor-filter", action="store_true",
                   help="take the argmax anchor per frame instead of the Bayes filter (with --photometric-weight 0: "
                        "the model's own, the paper's detector)")
    p.add_argument("--filter-sigma-mm", type=float, default=df.sigma_mm,
                   help=f"anchor filter: geodesic motion per frame (default {df.sigma_mm})")
    p.add_argument("--filter-jump", type=float, default=df.jump_prob,
                   help=f"anchor filter: per-frame jump probability (default {df.jump_prob})")
    p.add_argument("--photometric-weight", type=float, default=dp.weight,
                   help=f"weight of the shading-vs-anchor-depth score added to the model's anchor logits "
                        f"(0: off, the model alone; default {dp.weight})")
    p.add_argument("--no-photometric-roll", action="store_true",
                   help="detected rotation from the model's fine offset, not the selected anchor turned by the "
                        "photometric match's roll")
    p.add_argument("--roll-filter", action=argparse.BooleanOptionalAction, default=dr.enabled,
                   help=f"integrate the photometric roll over frames (roll_filter.py; default {dr.enabled})")
    p.add_argument("--roll-sharpness", type=float, default=dr.sharpness,
                   help=f"roll filter: likelihood exp(sharpness * correlation) (default {dr.sharpness})")
    p.add_argument("--roll-diffusion-deg", type=float, default=dr.diffusion_deg,
                   help=f"roll filter: random-walk std per frame (deg, default {dr.diffusion_deg})")
    p.add_argument("--roll-odometry", action=argparse.BooleanOptionalAction, default=dr.odometry,
                   help=f"roll filter: carry the belief by the frame-to-frame roll (default {dr.odometry})")
    p.add_argument("--depth-tau", type=float, default=dd.tau,
                   help=f"depth match: score -d2 / tau added to the anchor logits, where the model folder has "
                        f"depth_net.onnx (0: off; default {dd.tau})")
    p.add_argument("--depth-roll", action=argparse.BooleanOptionalAction, default=dd.roll,
                   help=f"detected rotation: the selected anchor turned by the depth match's roll, not the "
                        f"photometric match's (default {dd.roll})")
    p.add_argument("--depth-offset-invariance", type=float, default=dd.offset_invariance, metavar="LAM",
                   help=f"depth match: the share (0-1) of the frame's and anchor's mean depth offset left out of "
                        f"their distance (default {dd.offset_invariance})")
    p.add_argument("--depth-views-only", action=argparse.BooleanOptionalAction, default=dd.views_only,
                   help=f"depth match: only on priors with view sets (default {dd.views_only})")
    p.add_argument("--wall-align", action=argparse.BooleanOptionalAction, default=dw.enabled,
                   help=f"fit the network's depth to the prior's airway wall (wall_align.py; where the model folder has "
                        f"depth_net.onnx and the prior its surface; default {dw.enabled})")
    p.add_argument("--wall-margin-mm", type=float, default=dw.switch_margin_mm,
                   help=f"wall alignment: the fused pose replaces the tracked one where its RMS residual is lower by "
                        f"this (mm; default {dw.switch_margin_mm})")
    p.add_argument("--wall-max-depth-mm", type=float, default=dw.max_depth_mm,
                   help=f"wall alignment: depth beyond this is left out (mm; default {dw.max_depth_mm})")
    p.add_argument("--wall-predict", action=argparse.BooleanOptionalAction, default=dw.predict_motion,
                   help=f"wall alignment: move the previous output by the pose tracker's offset before its fit "
                        f"(default {dw.predict_motion})")
    p.add_argument("--wall-redetect-iterations", type=int, default=dw.redetect_iterations, metavar="N",
                   help=f"wall alignment: steps at most for the re-detection's fit (0: as the tracked pose's; "
                        f"default {dw.redetect_iterations})")
    p.add_argument("--wall-challenger", action=argparse.BooleanOptionalAction, default=dw.challenger,
                   help=f"wall alignment: keep the re-detection over frames as a second hypothesis (default "
                        f"{dw.challenger})")
    p.add_argument("--wall-outlier-mm", type=float, default=dw.outlier_mm, metavar="MM",
                   help=f"wall alignment: in the residual that judges, a depth point with no wall within the gate "
                        f"counts as this far from it (0: left out; default {dw.outlier_mm})")
    p.add_argument("--wall-evidence-frames", type=int, default=dw.evidence_frames, metavar="N",
                   help=f"wall alignment: judge the lock and a challenger by their residual over about N frames "
                        f"(0: one frame's; default {dw.evidence_frames})")
    p.add_argument("--wall-free-space-mm", type=float, default=dw.free_space_mm, metavar="MM",
                   help=f"wall alignment: added to the judge's residual per unit share of depth rays that would see "
                        f"through tissue (0: off; default {dw.free_space_mm})")
    p.add_argument("--wall-axis-gain", type=float, default=dw.axis_gain, metavar="G",
                   help=f"wall alignment: a kept lock moves along its optical axis by this share of the "
                        f"re-detection's offset along it, where that lies in the same tube (0: off; default "
                        f"{dw.axis_gain})")
    p.add_argument("--start-from-truth", action="store_true",
                   help="give each case's true first pose to the localizer before its first frame (Localizer.set_pose, "
                        "the node's /initialpose): what a registration at the start gives")
    p.add_argument("--pose-topic", default="/bronchoscope/pose")
    p.add_argument("--gt-topic", default="/bronchoscope/pose_gt")
    p.add_argument("--prior", type=Path, default=None, help="with --bag: the prior bundle, for branch accuracy")
    p.add_argument("--json", action="store_true", help="also print the result as one JSON line")
    a = p.parse_args(argv)
    from gabl_core.report import emit, table

    if a.bag is not None:
        row = evaluate_bag(a.bag, a.pose_topic, a.gt_topic, a.prior)
        emit({"bag": str(a.bag), "rows": [row]}, table([row], title=f"gabl evaluate --bag {a.bag}"), a.json)
        return 0
    if a.threads < 1 or (a.frames is not None and a.frames < 1):
        raise GablError("--threads and --frames must be >= 1", "pass positive numbers")
    try:
        fusion = FusionConfig(base_mm=a.base_mm, slope_mm=a.slope_mm, rot_weight_mm_per_deg=a.rot_weight)
    except ValueError as e:
        raise GablError(str(e), "pass finite, non-negative fusion numbers") from None
    try:
        anchor_filter = AnchorFilterConfig(enabled=not a.no_anchor_filter, sigma_mm=a.filter_sigma_mm,
                                           jump_prob=a.filter_jump)
    except ValueError as e:
        raise GablError(str(e), "pass --filter-sigma-mm > 0 and --filter-jump in (0, 1]") from None
    try:
        photometric = PhotometricConfig(weight=a.photometric_weight,
                                        roll=not a.no_photometric_roll)
    except ValueError as e:
        raise GablError(str(e), "pass --photometric-weight >= 0 (0 turns it off)") from None
    try:
        roll_filter = RollFilterConfig(enabled=a.roll_filter, sharpness=a.roll_sharpness,
                                       diffusion_deg=a.roll_diffusion_deg, odometry=a.roll_odometry)
    except ValueError as e:
        raise GablError(str(e), "pass --roll-sharpness > 0 and --roll-diffusion-deg > 0") from None
    try:
        depth_match = DepthMatchConfig(tau=a.depth_tau, roll=a.depth_roll, views_only=a.depth_views_only,
                                       offset_invariance=a.depth_offset_invariance)
    except ValueError as e:
        raise GablError(str(e), "pass --depth-tau >= 0 (0 turns the depth match off) and "
                        "--depth-offset-invariance in [0, 1]") from None
    try:
        wall_align = WallAlignConfig(enabled=a.wall_align, switch_margin_mm=a.wall_margin_mm,
                                     max_depth_mm=a.wall_max_depth_mm, predict_motion=a.wall_predict,
                                     redetect_iterations=a.wall_redetect_iterations, challenger=a.wall_challenger,
                                     outlier_mm=a.wall_outlier_mm, evidence_frames=a.wall_evidence_frames,
                                     free_space_mm=a.wall_free_space_mm, axis_gain=a.wall_axis_gain)
    except ValueError as e:
        raise GablError(str(e), "pass --wall-margin-mm >= 0, --wall-max-depth-mm > 0, "
                        "--wall-redetect-iterations >= 0, --wall-outlier-mm >= 0, --wall-evidence-frames >= 0, "
                        "--wall-free-space-mm >= 0 and --wall-axis-gain in [0, 1] (not with "
                        "--wall-evidence-frames)") from None
    if roll_filter.enabled and (depth_match.roll or not (photometric.weight > 0 and photometric.roll)):
        raise GablError("--roll-filter filters the photometric match's roll, which is off here (or replaced by "
                        "--depth-roll)", "drop --no-photometric-roll, --photometric-weight 0 and --depth-roll, or "
                        "drop --roll-filter")
    if a.plots is not None:   # before the first case runs, not after it
        from gabl_core.fileio import check_folder_writable
        check_folder_writable(a.plots, "--plots")
    runs, rows = [], []
    for case in find_cases(a.data):
        run = run_case(case, a.model, a.threads, fusion, a.frames, a.oracle, anchor_filter, photometric, roll_filter,
                       depth_match, wall_align, a.start_from_truth)
        runs.append(run)
        rows += case_rows(run)
        if a.plots is not None:
            plot_case(run, a.plots)
    rows += mean_rows(runs)
    from gabl_core.runtime.onnx_model import default_model_dir
    model = str(a.model or default_model_dir())
    title = (f"gabl evaluate: {model} on {a.data} ({len(runs)} cases; mm, deg, %"
             f"{'; started from the true first pose' if a.start_from_truth else ''})")
    if a.plots is not None:
        print(f"plots: {a.plots}/<case>_trajectory.png, <case>_error.png")
    emit({"model": model, "data": str(a.data), "fusion": asdict(fusion), "anchor_filter": asdict(anchor_filter),
          "photometric": asdict(photometric), "roll_filter": asdict(roll_filter), "depth_match": {**asdict(depth_match), "active": bool(runs) and all(r.depth_active for r in runs)},
          "wall_align": {**asdict(wall_align), "active": bool(runs) and all(r.T_unaligned is not None for r in runs)},
          "start_from_truth": a.start_from_truth, "rows": rows}, table(rows, title=title, columns=COLUMNS), a.json)
    return 0
