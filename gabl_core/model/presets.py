"""Model presets as data: every number of a GABL model, named. Same code, other numbers.

`paper` follows section 4.2 of the paper; `realtime` is the shipped default, sized for a 2-core CPU
(<= 20 ms per frame in onnxruntime with 2 threads); `tiny` is for tests only.
"""
from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict, dataclass, field, fields

from ..errors import GablError


@dataclass
class EncoderConf:
    block: str = "basic"            # "basic" (ResNetV2-18/34) or "bottleneck" (ResNetV2-50)
    layers: tuple = (2, 2, 2, 2)    # blocks per stage
    width: int = 64                 # channels of the stem / first stage (doubles per stage)
    norm: str = "batch"             # "batch" (BatchNorm, folds into conv) or "group" (GroupNorm); docs/model.md
    groups: int = 8                 # GroupNorm groups


@dataclass
class TransformerConf:
    num_layers: int = 4
    num_heads: int = 4              # query heads
    kv_heads: int = 2               # key/value heads (grouped-query attention)
    head_dim: int = 64
    intermediate: int = 768         # gated SiLU MLP width
    window: int = 64                # W: frames of causal context (sliding-window KV cache)
    rope_theta: float = 10000.0
    eps: float = 1e-6               # RMSNorm


FINE_FRAMES = ("reference", "anchor")


@dataclass
class ModelConf:
    preset: str = "realtime"
    input_size: int = 128           # RGB input H = W (px)
    depth_size: int = 64            # anchor / frame depth maps h = w (px)
    embed_dim: int = 256            # D, shared by every embedding
    rgb: EncoderConf = field(default_factory=EncoderConf)
    depth: EncoderConf = field(default_factory=EncoderConf)
    transformer: TransformerConf = field(default_factory=TransformerConf)
    pose_hidden: int = 256          # 3-layer pose MLP hidden width
    gcn_layers: int = 3
    use_gcn: bool = True            # ablation: False -> per-anchor linear layers, no tree
    use_regressor: bool = True      # ablation: no fine Pose Regressor
    use_tracker: bool = True        # ablation: no Pose Tracker
    use_matcher: bool = True        # ablation: no RGB-depth Matcher
    pose_keep_prob: float = 0.25    # Bernoulli keep probability of the pose embedding (paper)
    skip_rgb: bool = False          # heads read z_video + z_rgb: the frame's own embedding around the
                                    # Transformer (not in the paper; docs/model.md)
    depth_scale_mm: float = 10.0    # depth normalised inside the model as log(1 + d / scale)
    translation_scale_mm: float = 100.0   # pose-encoder input: canonical translation / this
    fine_scale_mm: float = 10.0     # fine offsets: translation / this (docs/architecture.md)
    fine_frame: str = "reference"   # fine offsets relative to: "reference" (the anchor's roll-free frame,
                                    # prior/anchors.py: reference_poses) or "anchor" (its pose, sampled roll)
    track_scale_mm: float = 1.0     # tracker offsets: translation / this
    match_scale_mm: float = 5.0     # matcher soft label exp(-d^2), d^2 = |dt/scale|^2 + |d rot6d|^2
    logvar_clamp: float = 10.0      # |log variance| bound (numerical safety)
    logvar_parts: int = 1           # log variances per pose head: 1 (the paper: one over the 9-d offset) or
                                    # 2 (translation, rotation apart: an unlearnable roll error then no longer
                                    # sets the translation's weight; docs/model.md, "Two log-variances")

    def __post_init__(self):
        if self.logvar_parts not in (1, 2):
            raise GablError(f"logvar_parts is {self.logvar_parts}", "use 1 (one log variance per head) or 2 "
                            "(translation and rotation apart)")
        if self.fine_frame not in FINE_FRAMES:
            raise GablError(f"unknown fine_frame '{self.fine_frame}'", f"use one of {', '.join(FINE_FRAMES)}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConf":
        d = copy.deepcopy(d)
        d.setdefault("fine_frame", "anchor")   # configurations saved before fine_frame existed
        sub = {"rgb": EncoderConf, "depth": EncoderConf, "transformer": TransformerConf}
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise GablError(f"unknown model settings {sorted(unknown)}", f"use only {sorted(known)}")
        for k, c in sub.items():
            if k in d and isinstance(d[k], dict):
                e = dict(d[k])
                if "layers" in e:
                    e["layers"] = tuple(e["layers"])
                d[k] = c(**e)
        return cls(**d)

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


PRESETS: dict[str, dict] = {
    # Section 4.2: 256x256, ResNetV2-50 RGB, ResNetV2-18 depth, Qwen3-0.6B (hidden 1024, 16 q / 8 kv
    # heads, head_dim 128, intermediate 3072, 28 layers) with head dim, hidden and intermediate
    # halved and 24 layers. Head counts are kept (the paper halves only the three sizes).
    "paper": dict(
        preset="paper", input_size=256, depth_size=64, embed_dim=512, pose_hidden=512,
        rgb=dict(block="bottleneck", layers=(3, 4, 6, 3), width=64),
        depth=dict(block="basic", layers=(2, 2, 2, 2), width=64),
        transformer=dict(num_layers=24, num_heads=16, kv_heads=8, head_dim=64, intermediate=1536,
                         window=64, rope_theta=1_000_000.0),
    ),
    # The shipped CPU model: ResNetV2-18 at width 32 on 128x128 RGB, ResNetV2-18 at width 16 on
    # 64x64 depth, D=256, 4 layers, GQA 4/2 heads.
    "realtime": dict(
        preset="realtime", input_size=128, depth_size=64, embed_dim=256, pose_hidden=256,
        rgb=dict(block="basic", layers=(2, 2, 2, 2), width=32),
        depth=dict(block="basic", layers=(2, 2, 2, 2), width=16),
        transformer=dict(num_layers=4, num_heads=4, kv_heads=2, head_dim=64, intermediate=768, window=64),
    ),
    # Tests only: the same architecture, tiny numbers.
    "tiny": dict(
        preset="tiny", input_size=32, depth_size=16, embed_dim=32, pose_hidden=32,
        rgb=dict(block="basic", layers=(1, 1, 1, 1), width=8, groups=4),
        depth=dict(block="basic", layers=(1, 1, 1, 1), width=8, groups=4),
        transformer=dict(num_layers=2, num_heads=4, kv_heads=2, head_dim=8, intermediate=64, window=16),
    ),
}


def get_preset(name: str, **overrides) -> ModelConf:
    """A preset's ModelConf, with top-level fields overridden (e.g. use_gcn=False)."""
    if name not in PRESETS:
        raise GablError(f"unknown model preset '{name}'", f"choose one of {', '.join(PRESETS)}")
    d = {"fine_frame": ModelConf.fine_frame, **copy.deepcopy(PRESETS[name])}
    d.update(overrides)
    return ModelConf.from_dict(d)
