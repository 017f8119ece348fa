"""`gabl train-depth`: train the monocular depth network (gabl_core/model/depth_net.py) on simulated cases.

Each case of `gabl simulate` holds its frames (rgb.npy) and their exact depth maps (depth.npy, at the
prior's depth size): the supervision is exact and free. Loss: L1 on log(1 + d / 10 mm), the form the
depth match compares (gabl_core/runtime/depth_match.py). AdamW, linear warmup, cosine to 5%; random
horizontal flips (with their depth), a brightness factor exp(0.15 N) per image, because auto-exposure
is not exact, and optionally (--blur-max-px) a Gaussian blur of random width per image, so that the
texture's sharpness, which the simulator's mesh resolution sets, cannot stand in for depth. Seeded. The
checkpoint is written every --checkpoint-every steps and at the end, atomically; `--resume` goes on from it. At the end the ONNX graph is written next to it
(OUT/depth_net.onnx); `gabl export --depth OUT/depth_net.onnx` puts it into a model folder.
"""
from __future__ import annotations

import argparse
import csv
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from gabl_core.errors import GablError
from gabl_core.runtime.onnx_model import CAMERA_KEYS, DEPTH_CAMERA_KEY, camera_mismatch


@dataclass(frozen=True)
class DepthTrainConf:
    steps: int = 2000
    batch: int = 32                 # frames per step (drawn from all cases at random)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    min_lr_ratio: float = 0.05
    brightness_std: float = 0.15    # log-normal brightness factor per image
    blur_max_px: float = 0.0        # Gaussian blur, sigma ~ U(0, this) px per image (0: none); see random_blur
    checkpoint_every: int = 250
    log_every: int = 25
    seed: int = 0
    init: str = ""                  # start from this checkpoint's weights (a fine-tune: fresh optimiser, step 0)


def lr_at(step: int, conf: DepthTrainConf) -> float:
    # Not training.train.lr_at: here the warmup ramps the cosine from step 0 (the shipped network's recipe).
    warm = min(1.0, (step + 1) / conf.warmup)
    p = step / max(1, conf.steps)
    return conf.lr * warm * (conf.min_lr_ratio + (1 - conf.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


def random_blur(x, sigma):
    """x: [B, C, H, W] blurred per image by a separable Gaussian of sigma: [B] px (0 leaves it as it is),
    edges reflected (the kernel cut to the image where 3 sigma would reach past it). -> [B, C, H, W]."""
    import torch
    import torch.nn.functional as F
    B, C, H, W = x.shape
    r = min(int(math.ceil(3 * float(sigma.max()))), H - 1, W - 1)   # reflect padding needs r < the size
    if r == 0:
        return x
    t = torch.arange(-r, r + 1, dtype=x.dtype)
    k = torch.exp(-0.5 * (t[None] / sigma.to(x.dtype).clamp_min(1e-3)[:, None]) ** 2)
    k = (k / k.sum(1, keepdim=True)).repeat_interleave(C, 0)            # [B * C, 2r + 1]
    y = F.pad(x.reshape(1, B * C, H, W), (r, r, 0, 0), mode="reflect")
    y = F.conv2d(y, k[:, None, None, :], groups=B * C)
    y = F.conv2d(F.pad(y, (0, 0, r, r), mode="reflect"), k[:, None, :, None], groups=B * C)
    return y.reshape(B, C, H, W)


def load_frames(folders: list[Path], net_conf) -> tuple[np.ndarray, np.ndarray, dict]:
    """Every case under the folders (a case, or a folder of cases) -> (rgb [N, H, W, 3] uint8,
    target [N, h, w] float32, camera: the cases' {"intrinsics", "depth_intrinsics"}), refused with the fix
    when a case lacks depth maps or has other sizes or another camera than the first."""
    from gabl_core.model.depth_conf import depth_target
    from training.data import find_cases, read_array, read_frames, read_meta, require_case_files
    rgb, target, cams = [], [], []
    for case in (c for f in folders for c in find_cases(Path(f))):
        require_case_files(case, ("rgb.npy", "poses.npy", "depth.npy"))
        r, d = read_frames(case)[0], read_array(case, "depth.npy")
        want_r, want_d = (net_conf.input_size,) * 2, (net_conf.depth_size,) * 2
        if r.shape[1:3] != want_r or d.shape[1:] != want_d or len(r) != len(d):
            raise GablError(f"{case}: frames {list(r.shape[1:3])} and depth maps {list(d.shape[1:])} ({len(r)} / {len(d)}), "
                            f"but the first case has {list(want_r)} and {list(want_d)}",
                            "train on cases simulated at one --size (and priors of one depth size)")
        meta = read_meta(case)
        cam = {k: meta[k] for k in CAMERA_KEYS} if all(k in meta for k in CAMERA_KEYS) else None
        first = next((c for c in cams if c is not None), None)
        if first is not None and cam is not None and (bad := camera_mismatch(first[1], cam)):
            raise GablError(f"{case}: its camera differs from that of {first[0]} ({bad})",
                            "train on cases simulated with one camera (one --size and --fov)")
        cams.append(None if cam is None else (case, cam))
        rgb.append(np.asarray(r)), target.append(depth_target(d, net_conf))
    if not rgb:
        raise GablError(f"no cases under {', '.join(map(str, folders))}", "pass folders written by `gabl simulate`")
    # A case of an older `gabl simulate` records no camera: then the network's goes unrecorded (and unchecked).
    camera = None if any(c is None for c in cams) else cams[0][1]
    return np.concatenate(rgb), np.concatenate(target), camera


def data_sizes(folders: list[Path]) -> tuple[int, int]:
    """(frame size, depth map size) of the first case: the network is made for them (square, depth = frame / 2)."""
    from training.data import find_cases, read_array, read_frames
    case = find_cases(Path(folders[0]))[0]
    H, W = read_frames(case)[0].shape[1:3]
    h, w = read_array(case, "depth.npy", mmap=True).shape[1:] if (case / "depth.npy").is_file() else (H // 2, W // 2)
    if H != W or h != w or H != 2 * h or H % 16:
        raise GablError(f"{case}: frames {H}x{W} and depth maps {h}x{w}; the depth network takes square frames, "
                        "a multiple of 16 px, with depth maps half as large", "simulate with --size 128 (the default model's)")
    return int(H), int(h)


def _rewrite_log(path: Path, upto: int) -> None:
    """log.csv with its header and the rows of steps <= upto (a resumed run logs the later ones again)."""
    from gabl_core.fileio import atomic_path
    rows = []
    if upto > 0 and path.is_file():
        with open(path, newline="") as f:
            rows = [r for r in list(csv.reader(f))[1:] if r and r[0].isdigit() and int(r[0]) <= upto]
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        csv.writer(f).writerows([["step", "loss_l1", "lr", "seconds"], *rows])


def save(path: Path, net, optim, step: int, conf: DepthTrainConf, run: float | None = None,
         elapsed: float = 0.0) -> None:
    import torch

    from gabl_core.fileio import atomic_path
    if not all(bool(torch.isfinite(v).all()) for v in net.state_dict().values() if v.is_floating_point()):
        raise GablError(f"the weights at step {step} are not finite, so {path} was not written",
                        "resume from the last checkpoint with a lower --lr")
    with atomic_path(path) as tmp:
        torch.save({"model": net.state_dict(), "optim": optim.state_dict(), "step": step, "run": run,
                    "elapsed": elapsed, "net_conf": net.conf.to_dict(), "train_conf": asdict(conf)}, tmp)


def load_net(path: Path):
    """A `gabl train-depth` checkpoint -> DepthNet in eval mode."""
    import torch

    from gabl_core.model.depth_conf import DepthNetConf
    from gabl_core.model.depth_net import DepthNet
    if not Path(path).is_file():
        raise GablError(f"{path} does not exist", "pass OUT/checkpoint.pt of `gabl train-depth`")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # noqa: BLE001 - torch raises several types for a damaged file
        state = None
    if not isinstance(state, dict) or not {"model", "net_conf"} <= set(state):
        raise GablError(f"{path} is not a `gabl train-depth` checkpoint", "pass OUT/checkpoint.pt of `gabl train-depth`")
    net = DepthNet(DepthNetConf(**state["net_conf"]))
    net.load_state_dict(state["model"])
    return net.eval()


def _init_weights(path: Path, net_conf) -> dict:
    """A checkpoint's model weights for a fine-tune, refused with the fix unless its network is this one."""
    import torch
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        model, saved = state["model"], state.get("net_conf", {})
    except Exception as e:  # noqa: BLE001 - torch raises several types for a missing or damaged file
        raise GablError(f"--init {path} is not a readable `gabl train-depth` checkpoint ({type(e).__name__})",
                        "pass a run's checkpoint.pt") from None
    asked = net_conf.to_dict()
    if differ := sorted(k for k in asked if k in saved and saved[k] != asked[k]):
        raise GablError(f"--init {path} is a network of other settings ({', '.join(f'{k} {saved[k]} here {asked[k]}' for k in differ)})",
                        "pass the same --width and data of the same --size as that run")
    from gabl_core.model.depth_net import DepthNet
    try:   # here, before the frames are read (gigabytes): weights of another layout fail now, not after
        DepthNet(net_conf).load_state_dict(model)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise GablError(f"--init {path}: its weights do not fit this network ({str(e).splitlines()[0][:120]})",
                        "pass a checkpoint of this version's `gabl train-depth`") from None
    return model


def train(folders: list[Path], out: Path, conf: DepthTrainConf, net_conf, resume: bool = False,
          progress: bool = True) -> Path:
    """-> OUT/depth_net.onnx, after conf.steps steps (from OUT/checkpoint.pt with resume)."""
    import torch
    from tqdm import tqdm

    from gabl_core.model.depth_net import DepthNet
    ckpt, log_path = out / "checkpoint.pt", out / "log.csv"
    if not resume and ckpt.exists():   # before the frames are read (gigabytes)
        raise GablError(f"{ckpt} exists", "pass --resume to go on from it, or choose another --out")
    state = None
    if resume and ckpt.is_file():
        try:
            state = torch.load(ckpt, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001 - torch raises several types for a damaged file
            raise GablError(f"{ckpt} is not a readable checkpoint ({type(e).__name__})",
                            "delete it to start again, or choose another --out") from None
    if state is not None:
        saved = {**state.get("net_conf", {}), **state.get("train_conf", {})}
        asked = {**net_conf.to_dict(), **asdict(conf)}
        # A setting newer than the checkpoint was, in effect, at its default there.
        was = {**net_conf.__class__().to_dict(), **asdict(DepthTrainConf())}
        if differ := sorted(k for k in asked if saved.get(k, was.get(k)) != asked[k]):
            raise GablError(f"{ckpt} was trained with other settings ({', '.join(f'{k} {saved.get(k, was.get(k))} now {asked[k]}' for k in differ)}), "
                            "so a resumed run would not be the run it continues",
                            "resume with the run's own options, or start a new --out")
    init = _init_weights(Path(conf.init), net_conf) if conf.init and state is None else None
    rgb, target, camera = load_frames(folders, net_conf)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(conf.seed)
    net = DepthNet(net_conf).train()
    if init is not None:
        net.load_state_dict(init)
    optim = torch.optim.AdamW(net.parameters(), lr=conf.lr, weight_decay=conf.weight_decay)
    start, run, elapsed = 0, None, 0.0
    if state is not None:
        net.load_state_dict(state["model"]), optim.load_state_dict(state["optim"])
        start, run, elapsed = int(state["step"]), state.get("run"), float(state.get("elapsed", 0.0))
    _rewrite_log(log_path, start)
    t0 = time.time() - elapsed
    bar = tqdm(range(start, conf.steps), initial=start, total=conf.steps, disable=not progress, desc="train-depth")
    for step in bar:
        rng = np.random.default_rng([conf.seed, step])   # step n draws the same batch after a resume
        for g in optim.param_groups:
            g["lr"] = lr_at(step, conf)
        i = rng.integers(0, len(rgb), conf.batch)
        x = torch.from_numpy(rgb[i]).permute(0, 3, 1, 2).float() / 255
        y = torch.from_numpy(target[i])[:, None]
        if rng.random() < 0.5:
            x, y = x.flip(-1), y.flip(-1)
        x = x * torch.from_numpy(np.exp(conf.brightness_std * rng.standard_normal((conf.batch, 1, 1, 1))).astype(np.float32))
        if conf.blur_max_px > 0:
            x = random_blur(x, torch.from_numpy(rng.uniform(0, conf.blur_max_px, conf.batch)))
        loss = (net(x) - y).abs().mean()
        if not torch.isfinite(loss):
            raise GablError(f"the loss at step {step} is not finite", "resume from the last checkpoint with a lower --lr")
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        run = loss.item() if run is None else 0.98 * run + 0.02 * loss.item()
        bar.set_postfix(l1=f"{run:.4f}")
        if (step + 1) % conf.log_every == 0 or step + 1 == conf.steps:
            with open(log_path, "a", newline="") as f:
                csv.writer(f).writerow([step + 1, f"{run:.5f}", f"{lr_at(step, conf):.3e}", f"{time.time() - t0:.1f}"])
        if (step + 1) % conf.checkpoint_every == 0 or step + 1 == conf.steps:
            save(ckpt, net, optim, step + 1, conf, run, time.time() - t0)
    return export_depth(net.eval(), out / "depth_net.onnx", camera=camera)


DEPTH_INPUTS, DEPTH_OUTPUTS = ["rgb"], ["log_depth"]


def export_depth(net, path: Path, fp16_weights: bool = True, camera: dict | None = None) -> Path:
    """DepthNet -> ONNX at `path` (atomic), with its numbers as metadata_props (depth_match reads them);
    fp16_weights: stored as float16 (onnx_weights.half_weights: half the file);
    camera: the training frames' {"intrinsics", "depth_intrinsics"} (dicts), checked against a model's on loading."""
    import json

    import onnx
    import torch

    from gabl_core.fileio import atomic_path

    from .onnx_weights import half_weights
    c = net.conf
    x = torch.zeros(1, 3, c.input_size, c.input_size)
    with atomic_path(path) as tmp:
        torch.onnx.export(net.eval(), (x,), str(tmp), input_names=DEPTH_INPUTS, output_names=DEPTH_OUTPUTS,
                          opset_version=17, dynamo=False)
        m = onnx.load(str(tmp))
        if fp16_weights:
            m = half_weights(m)
        meta = {"gabl_depth_net": json.dumps(c.to_dict())}
        if camera is not None:
            meta[DEPTH_CAMERA_KEY] = json.dumps(camera)
        for k, v in meta.items():
            m.metadata_props.add(key=k, value=v)
        onnx.checker.check_model(m)
        onnx.save(m, str(tmp))
    return path


def main(argv: list[str], prog: str = "gabl train-depth") -> int:
    from gabl_core.model.depth_conf import DepthNetConf
    d, n = DepthTrainConf(), DepthNetConf()
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--data", action="append", required=True, help="a `gabl simulate` folder (repeat for more)")
    p.add_argument("--out", required=True, help="run folder: checkpoint.pt, log.csv, depth_net.onnx")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--width", type=int, default=n.width, help=f"channels of the first stage (default {n.width})")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--blur-max-px", type=float, default=d.blur_max_px,
                   help="blur each training frame by a Gaussian of sigma ~ U(0, this) px (default 0: none)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--resume", action="store_true", help="go on from OUT/checkpoint.pt")
    p.add_argument("--init", type=Path, default=None, metavar="CHECKPOINT",
                   help="start from another run's weights (a fine-tune: its optimiser and step are not taken)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if min(a.steps, a.batch, a.width) < 1 or not (a.lr > 0) or a.threads < 0 or not (0 <= a.blur_max_px <= 8):
        raise GablError("--steps, --batch and --width must be >= 1, --lr > 0, --threads >= 0, --blur-max-px in [0, 8]",
                        "pass positive numbers (--blur-max-px from 0, none, to 8 px)")
    import torch
    if a.threads:
        torch.set_num_threads(a.threads)
    conf = replace(d, steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed, warmup=min(d.warmup, a.steps),
                   blur_max_px=a.blur_max_px, init=str(a.init.absolute()) if a.init else "")
    from gabl_core.fileio import check_folder_writable
    check_folder_writable(a.out)
    folders = [Path(x) for x in a.data]
    size, depth_size = data_sizes(folders)
    net_conf = replace(n, width=a.width, input_size=size, depth_size=depth_size)
    path = train(folders, Path(a.out), conf, net_conf, a.resume, not a.no_progress)
    print(f"depth network: {path}")
    return 0
