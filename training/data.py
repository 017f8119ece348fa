"""Clips for training: cases written by `gabl simulate` (docs/architecture.md, "Dataset on disk").

A batch holds clips of `cases_per_batch` cases only (default 1), so the anchor encoder (K depth maps
through the depth ResNet + GCN) runs once per case per step and its cost stays bounded whatever the
batch size; logits of a clip are taken against its own case's anchors.
Clip augmentation (paper 4.2): random frame skips of 1-5 between consecutive frames, 50% temporal
reversal. RGB is resized from the dataset size to the model input with cv2.INTER_AREA.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gabl_core.camera import Intrinsics
from gabl_core.errors import GablError
from gabl_core.model.posevec import pose_vector, relative_vector
from gabl_core.model.presets import ModelConf
from gabl_core.prior.anchors import fine_frames
from gabl_core.prior.bundle import PriorBundle


@dataclass(frozen=True)
class ClipConf:
    clip_len: int = 64          # S frames per clip (paper: 64)
    max_skip: int = 5           # frame steps drawn uniformly from 1..max_skip
    reverse_prob: float = 0.5
    clips_per_batch: int = 2    # B
    cases_per_batch: int = 1    # distinct cases per batch (anchor encoder runs once per case)
    label_view_mm: float = 5.0  # anchor label cost: |dt| mm + this * (1 - cos(view angle))
    label_sigma_mm: float = 4.0  # soft coarse target exp(-cost^2 / 2 sigma^2) over anchors; 0: one-hot (docs/model.md)
    view_sets_per_batch: int = 2  # priors with view sets (AnchorConf.views): the look-at set and this many - 1
                                  # others drawn per case and step (anchor-encoder cost; docs/model.md, "View sets")


def anchor_costs(poses: np.ndarray, anchor_poses: np.ndarray, view_mm: float) -> np.ndarray:
    """poses: [N, 4, 4], anchor_poses: [K, 4, 4] -> [N, K] label cost (mm).

    Cost = camera-centre distance (mm) + view_mm * (1 - cos angle between the optical axes), so at a
    bifurcation the anchor looking the same way wins over one equally near looking elsewhere. Roll is
    ignored (anchor rolls are random).
    """
    t, z = poses[:, :3, 3], poses[:, :3, 2]
    ta, za = anchor_poses[:, :3, 3], anchor_poses[:, :3, 2]
    return np.linalg.norm(t[:, None] - ta[None], axis=-1) + view_mm * (1 - z @ za.T)


def anchor_labels(poses: np.ndarray, anchor_poses: np.ndarray, view_mm: float) -> np.ndarray:
    """poses: [N, 4, 4], anchor_poses: [K, 4, 4] -> [N] index of the lowest-cost anchor (anchor_costs)."""
    out = np.empty(len(poses), dtype=np.int64)
    for s in range(0, len(poses), 4096):
        out[s:s + 4096] = anchor_costs(poses[s:s + 4096], anchor_poses, view_mm).argmin(1)
    return out


def soft_anchor_targets(poses: np.ndarray, anchor_poses: np.ndarray, view_mm: float, sigma_mm: float) -> np.ndarray:
    """poses: [N, 4, 4], anchor_poses: [K, 4, 4] -> [N, K] float32 rows summing to 1.

    The coarse target: exp(-cost^2 / 2 sigma^2) normalised over the anchors, so the anchors a few mm
    from the camera share the credit with the nearest one (sigma 0: one-hot at anchor_labels).
    """
    cost = anchor_costs(poses, anchor_poses, view_mm)
    if sigma_mm <= 0:
        out = np.zeros(cost.shape, np.float32)
        out[np.arange(len(cost)), cost.argmin(1)] = 1.0
        return out
    logit = -0.5 * (cost / sigma_mm) ** 2
    w = np.exp(logit - logit.max(1, keepdims=True))
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


class Case:
    """One simulated case, memory-mapped. Frame arrays: rgb [N, H, W, 3] uint8, depth [N, h, w] mm,
    poses [N, 4, 4] T_ct_cam; prior: its PriorBundle."""

    def __init__(self, path: Path, model: ModelConf, clip: ClipConf):
        self.path = path
        require_case_files(path, TRAIN_FILES)
        self.meta = read_meta(path)
        self.rgb, self.poses = read_frames(path)
        self.depth = read_array(path, "depth.npy", mmap=True)
        self.prior = PriorBundle.load(path / "prior.npz")
        ds = model.depth_size
        self.prior.check_compatible((ds, ds), Intrinsics.snrlab().scaled(ds), what=f"preset '{model.preset}'")
        n = len(self.poses)
        if not (len(self.rgb) == len(self.depth) == n) or self.depth.shape[1:] != (ds, ds):
            raise GablError(f"case {path}: rgb {self.rgb.shape}, depth {self.depth.shape} and poses "
                            f"{self.poses.shape} disagree (depth must be {ds}x{ds}, one per frame)",
                            "re-simulate the case with `gabl simulate`")
        if n < clip.clip_len:
            raise GablError(f"case {path} has {n} frames, fewer than a clip ({clip.clip_len})",
                            "simulate longer cases or pass a shorter --clip-len")
        C = self.prior.canonical_from_ct
        # Labels over all anchors, unless batches draw among view sets (then per clip, make_batch).
        all_sets = self.prior.view_sets <= clip.view_sets_per_batch
        self.labels = anchor_labels(self.poses, self.prior.anchor_poses, clip.label_view_mm) if all_sets else None
        self.pose_in = pose_vector(C @ self.poses, model.translation_scale_mm)
        self.match_pose = pose_vector(C @ self.poses, model.match_scale_mm)
        self.fine_frames = fine_frames(self.prior.anchor_poses, C, model.fine_frame)
        self.fine_target = (relative_vector(self.fine_frames[self.labels], self.poses, model.fine_scale_mm)
                            if all_sets else None)
        self.anchor_pose = pose_vector(C @ self.prior.anchor_poses, model.translation_scale_mm)
        self.adjacency = self.prior.anchor_adjacency(view_set=0)    # one view set's tree
        # With view sets a prior holds V x 512 depth maps (75 MB in float32 for 9 sets): kept in float16, as
        # the frames' depth.npy is, and widened per batch (anchor_inputs), so that 200 such cases fit in RAM.
        dtype = np.float32 if self.prior.view_sets == 1 else np.float16
        self.anchor_depth = self.prior.anchor_depths.astype(dtype)[:, None]
        self.prior.anchor_depths = self.anchor_depth[:, 0]      # one copy, not two

    def draw_view_sets(self, rng: np.random.Generator, n: int) -> np.ndarray | None:
        """-> anchor indices of the look-at set and n - 1 other view sets drawn at random, in set order
        (None: all of them, n >= the prior's view sets)."""
        V = self.prior.view_sets
        if n >= V:
            return None
        sets = np.sort(np.concatenate([[0], 1 + rng.choice(V - 1, n - 1, replace=False)]))
        k = self.prior.anchors_per_view
        return (sets[:, None] * k + np.arange(k)[None]).reshape(-1)

    def __len__(self) -> int:
        return len(self.poses)


TRAIN_FILES = ("meta.json", "rgb.npy", "depth.npy", "poses.npy", "prior.npz")


def require_case_files(case: Path, names: tuple[str, ...]) -> None:
    """GablError naming the files of `names` that the case folder lacks (train, evaluate, probes)."""
    missing = [n for n in names if not (case / n).is_file()]
    if missing:
        raise GablError(f"case {case} lacks {', '.join(missing)}",
                        "point at a folder written by `gabl simulate` (re-run it if it was interrupted)")


# One reading of a case's files for train, diagnose and evaluate: a damaged file is a GablError naming the
# case and the file, not numpy's or json's traceback.
RESIMULATE = "regenerate it with `gabl simulate`"


def read_array(case: Path, name: str, mmap: bool = False) -> np.ndarray:
    """case/name (.npy), memory-mapped with mmap; truncated or not an array: a GablError."""
    try:
        return np.load(case / name, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise GablError(f"case {case} has an unreadable array {name} ({e})", RESIMULATE) from None


def read_meta(case: Path) -> dict:
    """case/meta.json; not a JSON object: a GablError."""
    try:
        meta = json.loads((case / "meta.json").read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise GablError(f"case {case} has an unreadable meta.json ({e})", RESIMULATE) from None
    if not isinstance(meta, dict):
        raise GablError(f"case {case}: meta.json holds a {type(meta).__name__}, not an object", RESIMULATE)
    return meta


def read_frames(case: Path) -> tuple[np.ndarray, np.ndarray]:
    """-> (rgb [N, H, W, 3] uint8 memory-mapped, poses [N, 4, 4] finite), checked."""
    rgb, poses = read_array(case, "rgb.npy", mmap=True), read_array(case, "poses.npy")
    if (rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8 or poses.shape != (len(rgb), 4, 4)
            or not np.issubdtype(poses.dtype, np.number) or len(rgb) == 0):
        raise GablError(f"case {case}: rgb.npy is {rgb.dtype} {list(rgb.shape)} and poses.npy {poses.dtype} "
                        f"{list(poses.shape)}, expected [N, H, W, 3] uint8 and [N, 4, 4] numbers with N > 0", RESIMULATE)
    # A NaN pose would read as a divergence in training and a NaN metric in evaluation: the cause is named here.
    bad = np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))
    if len(bad):
        more = f" (and {len(bad) - 1} more frames)" if len(bad) > 1 else ""
        raise GablError(f"case {case}: poses.npy holds a non-finite ground-truth pose (NaN or inf) at frame {bad[0]}{more}",
                        RESIMULATE)
    return rgb, poses


def find_cases(data: Path) -> list[Path]:
    """One case folder, or the complete case folders inside `data` (a partial one, still being written by
    `gabl simulate`, starts with '.'). Used by train, evaluate and diagnose."""
    data = Path(data)
    if not data.is_dir():
        raise GablError(f"dataset {data} does not exist", "pass a folder written by `gabl simulate`")
    if (data / "meta.json").is_file():
        return [data]
    cases = sorted(p for p in data.iterdir() if p.is_dir() and not p.name.startswith(".") and (p / "meta.json").is_file())
    if not cases:
        raise GablError(f"{data} holds no case (no meta.json in it or its subfolders)",
                        "pass a case folder or a dataset folder written by `gabl simulate`")
    return cases


def sample_indices(rng: np.random.Generator, n: int, clip: ClipConf) -> np.ndarray:
    """-> [S] frame indices: random steps of 1..max_skip, reversed with probability reverse_prob."""
    steps = rng.integers(1, clip.max_skip + 1, clip.clip_len - 1)
    while steps.sum() > n - 1:           # a short case: shrink the steps until the clip fits
        steps = np.maximum(1, steps - 1)
    start = int(rng.integers(0, n - steps.sum()))
    idx = start + np.concatenate([[0], np.cumsum(steps)])
    return idx[::-1].copy() if rng.random() < clip.reverse_prob else idx


def resize_rgb(frames: np.ndarray, size: int) -> np.ndarray:
    """frames: [S, H, W, 3] uint8 -> [S, 3, size, size] float32 in [0, 1] (cv2.INTER_AREA)."""
    import cv2
    out = np.stack([f if f.shape[0] == size and f.shape[1] == size else
                    cv2.resize(np.ascontiguousarray(f), (size, size), interpolation=cv2.INTER_AREA) for f in frames])
    return out.transpose(0, 3, 1, 2).astype(np.float32) / 255.0


def make_batch(cases: list[Case], rng: np.random.Generator, model: ModelConf, clip: ClipConf) -> dict:
    """Draw a batch of clips_per_batch clips from cases_per_batch distinct cases.

    -> numpy dict: rgb [B, S, 3, H, W], depth [B, S, 1, h, w], pose [B, S, 9], match_pose [B, S, 9],
    anchor_label [B, S], anchor_target [B, S, K] (soft coarse target), fine_target [B, S, 9], track_target [B, S, 9], track_valid [B, S],
    case_slot [B] (index into `anchors`), case_index [C] (into `cases`), anchors: list of (anchor_depth [K,1,h,w], anchor_pose [K,9],
    adjacency [K,K]) per distinct case.
    """
    chosen = rng.choice(len(cases), size=min(clip.cases_per_batch, len(cases)), replace=False)
    slots = np.arange(clip.clips_per_batch) % len(chosen)
    subsets = [cases[i].draw_view_sets(rng, clip.view_sets_per_batch) for i in chosen]
    cols: dict[str, list] = {k: [] for k in ("rgb", "depth", "pose", "match_pose", "anchor_label", "anchor_target",
                                             "fine_target", "track_target", "track_valid")}
    for slot in slots:
        c, sub = cases[chosen[slot]], subsets[slot]
        idx = sample_indices(rng, len(c), clip)
        T = c.poses[idx]
        anchor_poses = c.prior.anchor_poses if sub is None else c.prior.anchor_poses[sub]
        if sub is None:
            labels, fine_target = c.labels[idx], c.fine_target[idx]
        else:   # labels among the drawn view sets' anchors
            labels = anchor_labels(T, anchor_poses, clip.label_view_mm)
            fine_target = relative_vector(c.fine_frames[sub][labels], T, model.fine_scale_mm)
        track = np.zeros((len(idx), 9), np.float32)
        track[1:] = relative_vector(T[:-1], T[1:], model.track_scale_mm)
        valid = np.ones(len(idx), bool)
        valid[0] = False
        cols["rgb"].append(resize_rgb(c.rgb[idx], model.input_size))
        cols["depth"].append(np.asarray(c.depth[idx], np.float32)[:, None])
        cols["pose"].append(c.pose_in[idx])
        cols["match_pose"].append(c.match_pose[idx])
        cols["anchor_label"].append(labels)
        cols["anchor_target"].append(soft_anchor_targets(T, anchor_poses, clip.label_view_mm, clip.label_sigma_mm))
        cols["fine_target"].append(fine_target)
        cols["track_target"].append(track)
        cols["track_valid"].append(valid)
    batch = {k: np.stack(v) for k, v in cols.items()}
    batch["case_slot"] = slots
    batch["case_index"] = chosen          # into `cases`, per slot of `anchors`
    batch["anchors"] = [anchor_inputs(cases[i], sub) for i, sub in zip(chosen, subsets)]
    return batch


def anchor_inputs(case: Case, sub: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> (anchor_depth [K', 1, h, w], anchor_pose [K', 9], adjacency [K', K']) of the anchors `sub` (None:
    all): one copy of the anchor tree per view set, block diagonal, so the GCN sees each set apart."""
    sets = case.prior.view_sets if sub is None else len(sub) // case.prior.anchors_per_view
    adjacency = np.kron(np.eye(sets, dtype=np.float32), case.adjacency) if sets > 1 else case.adjacency
    if sub is None:
        return case.anchor_depth.astype(np.float32, copy=False), case.anchor_pose, adjacency
    return case.anchor_depth[sub].astype(np.float32), case.anchor_pose[sub], adjacency
