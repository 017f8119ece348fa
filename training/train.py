"""`gabl train`: train a GABL model on simulated cases (one CPU, or torchrun over processes/GPUs).

Optimiser (paper 4.2): AdamW, lr 1e-3, betas (0.9, 0.99); here with a linear warmup (default 100
steps: the uncertainty heads and attention are unstable at full lr from random init) and cosine
decay to 5% of lr. Losses 1:1:1:1 (gabl_core/model/losses.py). Seeded: the batch of step n on rank r
is drawn from (seed, r, n), so a resumed run draws the same batches it would have drawn.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from gabl_core.errors import GablError


@dataclass(frozen=True)
class TrainConf:
    steps: int = 3000
    lr: float = 1e-3
    betas: tuple = (0.9, 0.99)
    weight_decay: float = 0.01
    warmup: int = 100
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    checkpoint_every: int = 200
    log_every: int = 10
    seed: int = 0
    frame_coarse_weight: float = 0.0   # extra coarse loss on each frame's RGB embedding, before the
                                       # Transformer (0: the paper's four losses; docs/model.md)
    loss_weights: tuple = (1.0, 1.0, 1.0, 1.0)   # coarse, fine, track, match: the paper's 1:1:1:1
    freeze_bn: bool = False   # BatchNorm layers normalise with their running statistics in training too,
                              # as the exported model does at inference (docs/model.md, "Train as it runs")
    precision: str = "fp32"   # forward pass: "fp32", or "bf16" autocast (PRECISIONS)


# "bf16": the forward under bfloat16 autocast; weights, gradients, AdamW and the loss reductions float32.
# On this machine's CPU (AMX, AVX512-BF16) a step is 1.45x faster (`gabl bench train`); GPUs were not
# measured; on a CPU without those instructions bfloat16 is emulated and slower. The export is float32.
PRECISIONS = ("fp32", "bf16")


def lr_at(step: int, conf: TrainConf) -> float:
    if step < conf.warmup:
        return conf.lr * (step + 1) / conf.warmup
    p = min(1.0, (step - conf.warmup) / max(1, conf.steps - conf.warmup))
    return conf.lr * (conf.min_lr_ratio + (1 - conf.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


def train_step_module(model, precision: str = "fp32"):
    """One nn.Module whose forward is the whole loss, so DistributedDataParallel sees every parameter.
    precision "bf16": the model's forward, heads included, under bfloat16 autocast; weights, gradients,
    the optimiser and the loss functions' inputs and reductions stay float32 (PRECISIONS)."""
    import torch

    from gabl_core.model.losses import gabl_losses

    class TrainStep(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, batch: dict, keep: torch.Tensor, generator: torch.Generator,
                    frame_coarse_weight: float = 0.0, loss_weights: tuple = (1.0, 1.0, 1.0, 1.0)):
            m = self.model
            device = batch["rgb"].device.type
            with torch.autocast(device, dtype=torch.bfloat16, enabled=precision == "bf16"):
                emb = torch.stack([m.encode_anchors(d, p, a) for d, p, a in batch["anchors"]])   # [C, K, D]
                out = m(batch["rgb"], emb[batch["case_slot"]], batch["pose"], keep,
                        batch["anchor_label"])   # regressor on the true anchor, its target's frame (docs/model.md)
                losses = gabl_losses(m, out, batch, generator, frame_coarse_weight, emb[batch["case_slot"]],
                                     dict(zip(("coarse", "fine", "track", "match"), loss_weights)))
            losses["anchor_acc"] = (out["anchor_index"] == batch["anchor_label"]).float().mean().detach()
            return losses

    if precision not in PRECISIONS:
        raise GablError(f"unknown precision '{precision}'", f"pass one of {', '.join(PRECISIONS)}")
    return TrainStep(model)


def native_bf16_cpu() -> bool:
    """Has oneDNN fast bfloat16 kernels for this CPU (AVX512 or newer; AVX512-BF16 and AMX run them natively)?"""
    import torch
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def precision_warning(precision: str, device_type: str) -> str | None:
    """A warning when bf16 would be slower than fp32: on a CPU without AVX512 oneDNN emulates bfloat16
    (measured on an AVX2-only AMD EPYC: a training step 13 times slower, docs/results/bf16_avx2_check.txt)."""
    if precision != "bf16" or device_type != "cpu" or native_bf16_cpu():
        return None
    return ("warning: this CPU has no fast bfloat16 (no AVX512), so --precision bf16 is emulated "
            "and much slower than fp32 here (13x per step on an AVX2 CPU); use --precision fp32 "
            "(`gabl bench train` measures both)")


def batch_to_torch(batch: dict, device) -> dict:
    """A batch of training.data.make_batch (numpy) -> the same keys as torch tensors on `device`."""
    import torch
    out = {k: torch.as_tensor(v, device=device) for k, v in batch.items() if k != "anchors"}
    out["anchors"] = [tuple(torch.as_tensor(x, device=device) for x in a) for a in batch["anchors"]]
    return out


def save_checkpoint(path: Path, model, optim, step: int, model_conf, train_conf: TrainConf, clip_conf) -> None:
    import torch

    from gabl_core.fileio import atomic_path
    # The loop stops before a non-finite step reaches the weights; this is the last guard of the file.
    bad = [k for k, v in model.state_dict().items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise GablError(f"the weights at step {step} are not finite ({', '.join(bad[:3])}), so {path} was not "
                        "written", "resume from the last checkpoint with a lower --lr")
    state = {"model": model.state_dict(), "optim": optim.state_dict(), "step": step,
             "model_conf": model_conf.to_dict(), "train_conf": asdict(train_conf), "clip_conf": asdict(clip_conf)}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


CHECKPOINT_KEYS = ("model", "model_conf", "step")   # what every checkpoint holds (`gabl train`, `gabl import`)


def load_checkpoint(path: Path, alternative: str = "") -> dict:
    """path -> the checkpoint dict, its keys checked. alternative: the command's other way, appended to the
    fix of a missing file (e.g. ", or pass --untrained")."""
    import torch
    path = Path(path)
    if path.is_dir():
        if (path / "frame_step.onnx").is_file():
            raise GablError(f"{path} is an exported model folder, not a checkpoint",
                            f"make a checkpoint of it with `gabl import {path} --out {path.name}.pt`, and pass that")
        raise GablError(f"{path} is a folder, not a checkpoint", "pass RUN_DIR/checkpoint.pt of `gabl train`")
    if not path.is_file():
        raise GablError(f"checkpoint {path} does not exist", f"train one with `gabl train`{alternative}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise GablError(f"{path} is not a readable checkpoint ({type(e).__name__})", "pass a RUN_DIR/checkpoint.pt") from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(state, dict) or k not in state]
    if missing or not isinstance(state["model"], dict) or not isinstance(state["model_conf"], dict):
        raise GablError(f"{path} is a torch file but not a checkpoint of `gabl train` or `gabl import` "
                        f"({'it lacks ' + ', '.join(missing) if missing else 'its model or model_conf is not a dict'})",
                        "pass a RUN_DIR/checkpoint.pt written by `gabl train` (or a file of `gabl import`)")
    return state


def model_conf_of(state: dict, path: Path):
    """The checkpoint's ModelConf, or a GablError if it cannot be read."""
    from gabl_core.model.presets import ModelConf
    try:
        return ModelConf.from_dict(state["model_conf"])
    except (KeyError, TypeError, ValueError) as e:
        raise GablError(f"{path}: its model_conf cannot be read ({type(e).__name__}: {e})",
                        "pass a checkpoint written by this version of `gabl train`") from None


def load_weights(module, weights: dict, path: Path) -> None:
    """module.load_state_dict, a mismatch a GablError naming the checkpoint."""
    try:
        module.load_state_dict(weights)
    except (RuntimeError, ValueError, KeyError) as e:
        raise GablError(f"{path}: its weights do not fit its configuration ({str(e).splitlines()[0]})",
                        "pass a checkpoint written by this version of `gabl train`") from None


def load_trained(path: Path, alternative: str = ""):
    """-> (GABL with the checkpoint's configuration and weights, the checkpoint dict)."""
    from gabl_core.model.gabl import GABL
    state = load_checkpoint(path, alternative)
    model = GABL(model_conf_of(state, path))
    load_weights(model, state["model"], path)
    return model, state


# ModelConf fields that change how a model is trained, not its weights: --init may change them.
TRAINING_ONLY = ("pose_keep_prob",)
# Ablation switches --init may turn off (True -> False), with the weights each drops: a switched-off
# head's; use_gcn has none (only the adjacency goes). Turning one on is refused: a head's weights would be
# missing, and layers trained without the adjacency are not a GCN's.
SWITCHES = {"use_gcn": None, "use_regressor": "regressor.", "use_tracker": "tracker.", "use_matcher": "matcher."}


def _switch_flags(keys: list[str]) -> str:
    return " ".join(f"--no-{k.removeprefix('use_')}" for k in keys)


def _conf_diff(saved: dict, model_conf, ignore: tuple[str, ...] = ()) -> dict:
    """{field: (saved, new)} of the ModelConf fields that differ (a checkpoint saved before a setting
    existed reads with its default)."""
    from gabl_core.model.presets import ModelConf
    a, b = ModelConf.from_dict(saved).to_dict(), model_conf.to_dict()
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if k not in ignore and a.get(k) != b.get(k)}


def _same_conf(saved: dict, model_conf, ignore: tuple[str, ...] = ()) -> bool:
    return not _conf_diff(saved, model_conf, ignore)


def load_init_weights(model, state: dict, model_conf, path: Path) -> list[str]:
    """--init: load `state`'s weights into `model` (of `model_conf`); -> the switches turned off.

    The configurations must match but for TRAINING_ONLY fields and components switched off here
    (the fine-tuning ablations of `python -m training.ablate --init`)."""
    model_conf_of(state, path)   # a clear error for an unreadable model_conf
    diff = _conf_diff(state["model_conf"], model_conf, ignore=TRAINING_ONLY)
    other = {k: v for k, v in diff.items() if k not in SWITCHES and (k, v) != ("logvar_parts", (1, 2))}
    if "logvar_parts" in other:
        raise GablError(f"{path} was trained with {other['logvar_parts'][0]} log variances per pose head, this run "
                        f"asks for {other['logvar_parts'][1]}", f"add --logvar-parts {other['logvar_parts'][0]} "
                        "(as the checkpoint was trained); only 1 -> 2 can be widened")
    if other:
        raise GablError(f"{path} was trained with another model configuration "
                        f"({', '.join(f'{k}: {a} there, {b} here' for k, (a, b) in other.items())})",
                        "pass --init a checkpoint of the same --preset and options")
    turned_on = [k for k, (was, now) in diff.items() if k in SWITCHES and now and not was]
    if turned_on:
        raise GablError(f"{path} was trained without {', '.join(k.removeprefix('use_') for k in turned_on)}: "
                        "--init cannot add a component its weights lack",
                        f"add {_switch_flags(turned_on)} (as the checkpoint was trained), or train from scratch")
    off = [k for k, (was, now) in diff.items() if k in SWITCHES and was and not now]
    dropped = tuple(SWITCHES[k] for k in off if SWITCHES[k])
    weights = {k: v for k, v in state["model"].items() if not k.startswith(dropped)}
    if "logvar_parts" in diff:
        weights = _split_logvar(weights)
    load_weights(model, weights, path)
    return off


def _split_logvar(weights: dict) -> dict:
    """A 1-log-variance checkpoint's pose heads -> 2 (translation, rotation): the last layer's log-variance
    row is copied into both, so the widened head starts where the old one was."""
    import torch

    from gabl_core.model.heads import PoseHead
    last = len(PoseHead(1, 1, 1.0).mlp) - 1            # the index of the head's output layer
    out = dict(weights)
    for head in ("regressor", "tracker"):
        for part in ("weight", "bias"):
            k = f"{head}.mlp.{last}.{part}"
            if k in out and out[k].shape[0] == 9 + 1:  # 9 pose numbers + 1 log variance
                out[k] = torch.cat([out[k], out[k][9:10]], 0)
    return out


def set_batchnorm_training(model, training: bool) -> None:
    """Switch only the BatchNorm layers: False = running statistics, not updated (as exported);
    True = each batch's statistics, running ones updated (as in training)."""
    import torch
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.train(training)


# TrainConf fields a resumed run may change: the length of the schedule, the bookkeeping, and the lr (the
# remedy for a divergence). Any other difference would make the resumed run another one than it continues.
RESUME_MAY_CHANGE = ("steps", "checkpoint_every", "log_every", "lr")
RUN_FILES = ("checkpoint.pt", "log.csv", "config.json", "tb")   # what a run writes into RUN_DIR
LOG_FIELDS = ["step", "total", "coarse", "fine", "track", "match", "coarse_frame", "anchor_acc", "lr", "frames_per_s",
              "elapsed_s"]


# The options of the TrainConf and ClipConf fields not named as their option (others have none: max_skip, betas, ...).
OPTION_OF = {"clips_per_batch": "--batch", "label_sigma_mm": "--label-sigma", "label_view_mm": "--label-view-mm"}
HAS_OPTION = ("seed", "warmup", "frame_coarse_weight", "loss_weights", "freeze_bn", "precision",
              "clip_len", "cases_per_batch", "view_sets_per_batch")


def _option(field: str) -> str:
    return OPTION_OF.get(field) or ("--" + field.replace("_", "-") if field in HAS_OPTION else field)


def _plain(v):
    """Lists (a checkpoint's tuples after a round trip) as tuples, so saved and new settings compare."""
    return tuple(_plain(x) for x in v) if isinstance(v, (list, tuple)) else v


def resume_diff(state: dict, train_conf: TrainConf, clip_conf) -> dict:
    """{option: (checkpoint's, this run's)} of the training settings a resume may not change (a setting
    saved before it existed reads with its default)."""
    from .data import ClipConf
    out = {}
    for saved, new, default in ((state.get("train_conf"), asdict(train_conf), asdict(TrainConf())),
                                (state.get("clip_conf"), asdict(clip_conf), asdict(ClipConf()))):
        old = {**default, **(saved or {})}
        out.update({k: (old[k], v) for k, v in new.items()
                    if k not in RESUME_MAY_CHANGE and _plain(old.get(k)) != _plain(v)})
    return out


def check_resume(state: dict, path: Path, model_conf, train_conf: TrainConf, clip_conf) -> int:
    """The checkpoint to resume -> its step; GablError when it cannot continue into this run."""
    if state.get("optim") is None:
        how = "written by `gabl import`" if "imported" in state else "saved without it"
        raise GablError(f"{path} holds weights without an optimiser state ({how}), so it cannot be resumed",
                        "train from it with --init instead of --resume")
    if not _same_conf(state["model_conf"], model_conf):
        raise GablError(f"{path} was trained with another model configuration",
                        "resume with the same --preset and switches, or choose another --out")
    try:
        step = int(state["step"])
    except (TypeError, ValueError):
        raise GablError(f"{path} has no readable step ({state['step']!r})", "pass a checkpoint of `gabl train`") from None
    if train_conf.steps < step:
        raise GablError(f"{path} is at step {step}, past --steps {train_conf.steps}: resuming would do nothing",
                        f"pass --steps above {step} to train on, or export the checkpoint as it is")
    if diff := resume_diff(state, train_conf, clip_conf):
        raise GablError(f"{path} was trained with other settings ({', '.join(f'{_option(k)}: {a} there, {b} here' for k, (a, b) in diff.items())})",
                        "resume with the options it was trained with (only --steps, --lr, --checkpoint-every and "
                        "--log-every may change), or start a new run from it with --init")
    return step


def check_run_folder(out: Path, resume: bool, overwrite: bool) -> None:
    """Before any work: --out must be a writable folder, and a run in it is continued (--resume) or
    replaced (--overwrite), never overwritten by accident."""
    from gabl_core.fileio import check_folder_writable
    check_folder_writable(out)
    if resume and overwrite:
        raise GablError("--resume and --overwrite contradict each other", "pass one of them")
    held = [n for n in ("checkpoint.pt", "log.csv") if (out / n).exists()]
    if held and not (resume or overwrite):
        raise GablError(f"--out {out} holds a run ({', '.join(held)})",
                        "pass --resume to continue it, --overwrite to replace it, or choose another --out")


def trim_log(path: Path, step: int) -> None:
    """Keep the rows of log.csv up to `step` (a resumed run logs the steps after its checkpoint again)."""
    from gabl_core.fileio import atomic_path
    with open(path, newline="") as f:
        # a row cut off mid-write (missing cells) goes, even if what is left of its step reads as a number
        rows = [r for r in csv.DictReader(f) if None not in r.values() and _log_step(r) <= step]
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)


def _log_step(row: dict) -> float:
    try:
        return float(row.get("step") or "inf")
    except ValueError:
        return math.inf   # an unreadable row (a write cut off) goes


def train(data: Path | list[Path], out: Path, model_conf, train_conf: TrainConf, clip_conf, resume: bool = False,
          progress: bool = True, init: Path | None = None, overwrite: bool = False) -> dict:
    """Train on the cases of one or several dataset folders; returns {"step", "frames_per_s", "losses"} of
    the last logged window (rank 0).

    init: a checkpoint whose weights start this run (fine-tuning or continuing across sessions with a
    new schedule: fresh optimiser, step 0); `resume` continues this run's own checkpoint instead;
    `overwrite` replaces a run in `out` (without either, a run there is refused).
    """
    import numpy as np
    import torch
    import torch.distributed as dist
    from tqdm import tqdm

    from gabl_core.fileio import atomic_path
    from gabl_core.model.gabl import GABL, parameter_counts

    from .data import Case, find_cases, make_batch

    out = Path(out)
    ckpt_path = out / "checkpoint.pt"
    log_path = out / "log.csv"
    # Checked before the cases load (minutes for a large dataset): the output, and the checkpoints read.
    check_run_folder(out, resume, overwrite)
    resuming = resume and ckpt_path.is_file()
    start, saved_step = 0, None
    if resuming:
        resume_state = load_checkpoint(ckpt_path)
        start = saved_step = check_resume(resume_state, ckpt_path, model_conf, train_conf, clip_conf)
    init_state = load_checkpoint(init) if init is not None and not resuming else None

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if resuming and start == train_conf.steps:
        if rank == 0:
            print(f"{ckpt_path} is at step {start} = --steps: nothing to train")
        return {}
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")

    folders = [Path(d) for d in (data if isinstance(data, (list, tuple)) else [data])]
    # A case reached through two folders (or links) is trained on once.
    paths = list(dict.fromkeys(p.resolve() for d in folders for p in find_cases(d)))
    cases = [Case(p, model_conf, clip_conf) for p in paths]
    # The anchors a batch holds per case (all of them, or the drawn view sets'): stacked across cases.
    Ks = {c.prior.anchors_per_view * min(c.prior.view_sets, clip_conf.view_sets_per_batch) for c in cases}
    if len(Ks) > 1 and clip_conf.cases_per_batch > 1:
        raise GablError(f"cases have different anchor counts per batch {sorted(Ks)}", "use --cases-per-batch 1")
    torch.manual_seed(train_conf.seed)
    model = GABL(model_conf).to(device)
    optim = torch.optim.AdamW(model.parameters(), lr=train_conf.lr, betas=tuple(train_conf.betas),
                              weight_decay=train_conf.weight_decay)
    if init_state is not None:
        off = load_init_weights(model, init_state, model_conf, init)
        if rank == 0:
            print(f"weights from {init} (step {init_state['step']}); new optimiser and schedule"
                  + (f"; switched off: {', '.join(k.removeprefix('use_') for k in off)}" if off else ""))
    if resuming:
        load_weights(model, resume_state["model"], ckpt_path)
        load_weights(optim, resume_state["optim"], ckpt_path)
        old_lr = (resume_state.get("train_conf") or {}).get("lr", train_conf.lr)
        if rank == 0 and old_lr != train_conf.lr:
            print(f"note: lr {old_lr:g} -> {train_conf.lr:g} from step {start}", file=sys.stderr)
        del resume_state
    elif resume and rank == 0:
        print(f"no checkpoint in {out}: starting from step 0", file=sys.stderr)
    step_module = train_step_module(model, train_conf.precision)
    if rank == 0 and (warning := precision_warning(train_conf.precision, device.type)):
        print(warning, file=sys.stderr)
    if world > 1:
        step_module = torch.nn.parallel.DistributedDataParallel(step_module, device_ids=[device.index] if device.type == "cuda" else None)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        if overwrite:   # --overwrite: the old run goes (its other files, e.g. notes, stay)
            for name in RUN_FILES:
                old = out / name
                shutil.rmtree(old) if old.is_dir() else old.unlink(missing_ok=True)
        counts = parameter_counts(model)
        print(f"model '{model_conf.preset}': " + ", ".join(f"{k} {v / 1e6:.2f}M" for k, v in counts.items()))
        print(f"{len(cases)} cases, {world} process(es), {clip_conf.clips_per_batch} clips x {clip_conf.clip_len} "
              f"frames per process per step, steps {start} -> {train_conf.steps}")
        with atomic_path(out / "config.json") as tmp:
            tmp.write_text(json.dumps({"model": model_conf.to_dict(), "train": asdict(train_conf),
                                       "clip": asdict(clip_conf), "world_size": world,
                                       "data": [str(d) for d in folders]}, indent=1))
    fields = LOG_FIELDS
    log_file = None
    if rank == 0:
        new = not (resume and log_path.is_file())
        if not new:
            trim_log(log_path, start)
        log_file = open(log_path, "w" if new else "a", newline="")
        writer = csv.DictWriter(log_file, fieldnames=fields)
        if new:
            writer.writeheader()
    tb = None
    if rank == 0:
        try:
            from torch.utils.tensorboard import SummaryWriter
            tb = SummaryWriter(str(out / "tb"))
        except Exception:  # noqa: BLE001 - TensorBoard is optional
            tb = None

    frames_per_step = clip_conf.clips_per_batch * clip_conf.clip_len * world
    bar = tqdm(total=train_conf.steps, initial=start, disable=not (progress and rank == 0), unit="step",
               dynamic_ncols=True)
    t0 = time.perf_counter()
    win_t, win_frames, acc, last = time.perf_counter(), 0, {}, {}
    model.train()
    if train_conf.freeze_bn:
        set_batchnorm_training(model, False)
    step = start
    for step in range(start, train_conf.steps):
        rng = np.random.default_rng([train_conf.seed, rank, step])
        gen = torch.Generator().manual_seed(int(rng.integers(2 ** 62)))
        batch = batch_to_torch(make_batch(cases, rng, model_conf, clip_conf), device)
        B, S = batch["rgb"].shape[:2]
        keep = (torch.rand(B, S, generator=gen) < model_conf.pose_keep_prob).to(device)
        for g in optim.param_groups:
            g["lr"] = lr_at(step, train_conf)
        losses = step_module(batch, keep, gen, train_conf.frame_coarse_weight,
                             train_conf.loss_weights)
        optim.zero_grad(set_to_none=True)
        losses["total"].backward()
        # The total norm before clipping: a NaN or inf gradient must stop the run before optim.step() puts
        # it into the weights (clipping would not remove it). DDP all-reduces first: every rank agrees.
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), train_conf.grad_clip)
        if not (torch.isfinite(losses["total"]) and torch.isfinite(grad_norm)):
            if log_file is not None:
                log_file.close()
            last_ckpt = (f"the last checkpoint is {ckpt_path} (step {saved_step})" if saved_step is not None
                         else "no checkpoint was saved yet")
            raise GablError(f"training diverged at step {step} (loss {losses['total'].item():g}, gradient norm "
                            f"{grad_norm.item():g}); the weights were not updated, and {last_ckpt}",
                            (f"resume it with --resume and a lower --lr" if saved_step is not None
                             else "train again with a lower --lr"))
        optim.step()
        win_frames += frames_per_step
        for k, v in losses.items():
            acc[k] = acc.get(k, 0.0) + float(v.detach())
        acc["n"] = acc.get("n", 0) + 1
        bar.update(1)
        done = step + 1
        if rank == 0 and (done % train_conf.log_every == 0 or done == train_conf.steps):
            dt = time.perf_counter() - win_t
            n = acc.pop("n")
            last = {k: v / n for k, v in acc.items()}
            last.update(step=done, lr=lr_at(step, train_conf), frames_per_s=win_frames / dt,
                        elapsed_s=time.perf_counter() - t0)
            writer.writerow({k: (f"{last[k]:.6g}" if k in last else "") for k in fields})
            log_file.flush()
            if tb is not None:
                for k, v in last.items():
                    tb.add_scalar(k, v, done)
            bar.set_postfix(loss=f"{last['total']:.3f}", fps=f"{last['frames_per_s']:.0f}")
            win_t, win_frames, acc = time.perf_counter(), 0, {}
        if rank == 0 and (done % train_conf.checkpoint_every == 0 or done == train_conf.steps):
            save_checkpoint(ckpt_path, model, optim, done, model_conf, train_conf, clip_conf)
            saved_step = done
    bar.close()
    if log_file is not None:
        log_file.close()
    if tb is not None:
        tb.close()
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    if rank == 0 and last:
        print(f"step {last['step']}: loss {last['total']:.4f} ({', '.join(f'{k} {last[k]:.3f}' for k in ('coarse', 'fine', 'track', 'match') if k in last)}), "
              f"{last['frames_per_s']:.1f} frames/s, {last['elapsed_s']:.1f} s; checkpoint {ckpt_path}")
    return last


def _loss_weights(text: str) -> tuple[float, ...]:
    try:
        w = tuple(float(x) for x in text.split(","))
    except ValueError:
        w = ()
    if len(w) != 4 or not all(math.isfinite(x) and x >= 0 for x in w):
        raise GablError(f"--loss-weights must be four numbers >= 0 (got '{text}')",
                        "pass coarse,fine,track,match weights, e.g. 1,1,1,1")
    return w


def build_parser(prog: str) -> argparse.ArgumentParser:
    from gabl_core.model.presets import FINE_FRAMES

    from .data import ClipConf
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="realtime", help="model preset (gabl_core/model/presets.py)")
    p.add_argument("--data", required=True, type=Path, action="append",
                   help="dataset folder written by `gabl simulate`; repeat to train on several (e.g. clips from "
                        "the start and clips --start-s 0,60 in: docs/model_card.md)")
    p.add_argument("--out", required=True, type=Path, help="RUN_DIR: checkpoint.pt, log.csv, config.json")
    p.add_argument("--steps", type=int, default=TrainConf.steps)
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt (the same options; "
                   "--steps, --lr, --checkpoint-every and --log-every may change)")
    p.add_argument("--overwrite", action="store_true", help="replace a run already in RUN_DIR")
    p.add_argument("--init", type=Path, default=None,
                   help="start from this checkpoint's weights (same preset; --no-... may switch a component off), "
                        "with a new optimiser and lr schedule")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=TrainConf.lr)
    p.add_argument("--warmup", type=int, default=TrainConf.warmup)
    p.add_argument("--batch", type=int, default=2, help="clips per process per step")
    p.add_argument("--clip-len", type=int, default=64)
    p.add_argument("--cases-per-batch", type=int, default=1)
    p.add_argument("--checkpoint-every", type=int, default=TrainConf.checkpoint_every)
    p.add_argument("--log-every", type=int, default=TrainConf.log_every)
    p.add_argument("--label-sigma", type=float, default=ClipConf.label_sigma_mm,
                   help="soft coarse target width (mm); 0: one-hot nearest anchor")
    p.add_argument("--label-view-mm", type=float, default=ClipConf.label_view_mm,
                   help="anchor label cost: mm per unit of (1 - cos) between the optical axes (default 5); priors "
                        "with view sets need more to tell their views apart (docs/model.md, 'View sets')")
    p.add_argument("--view-sets-per-batch", type=int, default=ClipConf.view_sets_per_batch,
                   help="priors with view sets: the look-at set and this many - 1 drawn per case and step")
    p.add_argument("--pose-keep-prob", type=float, default=None,
                   help="Bernoulli keep probability of the pose tokens (preset: 0.25, the paper's; its dropout ablation)")
    p.add_argument("--fine-frame", choices=FINE_FRAMES, default=None,
                   help="fine offsets relative to the anchor's roll-free 'reference' frame (the presets') or its 'anchor' pose")
    p.add_argument("--skip-rgb", action="store_true",
                   help="the heads read z_video + z_rgb (the frame's embedding around the Transformer; not in the paper)")
    p.add_argument("--logvar-parts", type=int, choices=(1, 2), default=None,
                   help="log variances per pose head: 1 (the paper's, the presets') or 2 (translation and rotation "
                        "apart); --init from a 1 widens the heads (docs/model.md)")
    p.add_argument("--loss-weights", default=",".join(f"{w:g}" for w in TrainConf.loss_weights),
                   help="weights of the coarse, fine, track and match losses (the paper's: 1,1,1,1)")
    p.add_argument("--frame-coarse-weight", type=float, default=TrainConf.frame_coarse_weight,
                   help="weight of an extra coarse loss on each frame's RGB embedding before the Transformer "
                        "(0: the paper's losses only)")
    p.add_argument("--freeze-bn", action="store_true",
                   help="BatchNorm uses its running statistics in training too, as the exported model does")
    p.add_argument("--precision", choices=PRECISIONS, default=TrainConf.precision,
                   help="forward pass precision: bf16 autocast (1.45x faster per step on an AMX CPU, 13x slower on an "
                        "AVX2-only one, where bfloat16 is emulated: `gabl bench train`); weights and optimiser stay float32")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--no-progress", action="store_true")
    for s in ("gcn", "regressor", "tracker", "matcher"):
        p.add_argument(f"--no-{s}", action="store_true", help=f"ablation: without the {s}")
    return p


def check_options(args: argparse.Namespace) -> None:
    """The numeric options' ranges, before anything is read or written."""
    for name, v in (("--steps", args.steps), ("--batch", args.batch), ("--clip-len", args.clip_len),
                    ("--cases-per-batch", args.cases_per_batch), ("--checkpoint-every", args.checkpoint_every),
                    ("--log-every", args.log_every)):
        if v < 1:
            raise GablError(f"{name} must be at least 1 (got {v})", f"pass a positive {name}")
    for name, v in (("--warmup", args.warmup), ("--seed", args.seed), ("--threads", args.threads)):
        if v < 0:
            raise GablError(f"{name} must be >= 0 (got {v})", f"pass 0 or a positive {name}")
    if not (math.isfinite(args.lr) and args.lr >= 0):
        raise GablError(f"--lr must be a finite number >= 0 (got {args.lr})", "pass e.g. --lr 1e-3")
    if not (math.isfinite(args.frame_coarse_weight) and args.frame_coarse_weight >= 0):
        raise GablError(f"--frame-coarse-weight must be >= 0 and finite (got {args.frame_coarse_weight})",
                        "pass 0 to switch it off, or a weight such as 1")
    if not (math.isfinite(args.label_sigma) and args.label_sigma >= 0):
        raise GablError(f"--label-sigma must be >= 0 mm (got {args.label_sigma})", "pass 0 for one-hot labels or a width in mm")
    if not (math.isfinite(args.label_view_mm) and args.label_view_mm >= 0):
        raise GablError(f"--label-view-mm must be >= 0 (got {args.label_view_mm})", "pass a cost in mm, e.g. 5")
    if args.view_sets_per_batch < 1:
        raise GablError(f"--view-sets-per-batch must be at least 1 (got {args.view_sets_per_batch})",
                        "pass 1 for the look-at anchors only, or more")


def main(argv: list[str], prog: str = "gabl train") -> int:
    args = build_parser(prog).parse_args(argv)
    import torch

    from gabl_core.model.presets import get_preset

    from .data import ClipConf
    check_options(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = {} if args.fine_frame is None else {"fine_frame": args.fine_frame}
    if args.pose_keep_prob is not None:
        if not 0.0 <= args.pose_keep_prob <= 1.0:
            raise GablError(f"--pose-keep-prob must be in [0, 1] (got {args.pose_keep_prob})", "pass a probability")
        overrides["pose_keep_prob"] = args.pose_keep_prob
    if args.skip_rgb:
        overrides["skip_rgb"] = True
    if args.logvar_parts is not None:
        overrides["logvar_parts"] = args.logvar_parts
    model_conf = get_preset(args.preset, use_gcn=not args.no_gcn, use_regressor=not args.no_regressor,
                            use_tracker=not args.no_tracker, use_matcher=not args.no_matcher, **overrides)
    if args.clip_len > model_conf.transformer.window:
        print(f"note: clips of {args.clip_len} frames exceed the window {model_conf.transformer.window}", file=sys.stderr)
    train_conf = replace(TrainConf(), steps=args.steps, seed=args.seed, lr=args.lr, warmup=args.warmup,
                         checkpoint_every=args.checkpoint_every, log_every=args.log_every,
                         frame_coarse_weight=args.frame_coarse_weight, freeze_bn=args.freeze_bn, precision=args.precision,
                         loss_weights=_loss_weights(args.loss_weights))
    # What counts is whether weights come from somewhere: --resume into a run without a checkpoint starts from scratch.
    if args.freeze_bn and args.init is None and not (args.resume and (args.out / "checkpoint.pt").is_file()):
        raise GablError("--freeze-bn keeps the running statistics of the weights it starts from; from scratch "
                        "they are 0 and 1, so BatchNorm would not normalise at all",
                        "pass --init a trained checkpoint (or --resume a run) with --freeze-bn")
    clip_conf = ClipConf(clip_len=args.clip_len, clips_per_batch=args.batch, cases_per_batch=args.cases_per_batch,
                         label_sigma_mm=args.label_sigma, label_view_mm=args.label_view_mm,
                         view_sets_per_batch=args.view_sets_per_batch)
    train(args.data, args.out, model_conf, train_conf, clip_conf, resume=args.resume, progress=not args.no_progress,
          init=args.init, overwrite=args.overwrite)
    return 0


if __name__ == "__main__":
    from gabl_core.cli import run_module
    sys.exit(run_module("training.train", sys.argv[1:], prog="gabl train"))
