"""How an exported graph stores its weights: float32, or float16 read back by a Cast to float32.

float16 storage halves a file and keeps float32 arithmetic (onnxruntime folds the Casts when it loads the
graph): the weights are rounded to float16 once, nothing else changes. `gabl train-depth` stores the depth
network so, `gabl export` the anchor encoder (run once per patient, so its file is pure size); the frame
step stays float32. `full_weights` undoes it, for `gabl import`.
"""
from __future__ import annotations

import hashlib

import numpy as np

WEIGHT_TYPES = ("float16", "float32")
SUFFIX = "_fp16"          # a float16 initializer's name: its float32 tensor's name + SUFFIX
MIN_SIZE = 16             # smaller weights (scalars, shape constants) stay as they are


def half_weights(m: "onnx.ModelProto") -> "onnx.ModelProto":
    """Each float32 initializer of >= MIN_SIZE values -> a float16 one and a Cast to float32 under the old
    name, in place; returns m."""
    import onnx
    from onnx import helper, numpy_helper
    g = m.graph
    casts = []
    for init in g.initializer:
        if init.data_type != onnx.TensorProto.FLOAT or np.prod(init.dims) < MIN_SIZE:
            continue
        name = init.name
        init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init).astype(np.float16), name + SUFFIX))
        casts.append(helper.make_node("Cast", [name + SUFFIX], [name], to=onnx.TensorProto.FLOAT))
    for i, node in enumerate(casts):   # first: a graph's nodes are in topological order
        g.node.insert(i, node)
    return m


def full_weights(m: "onnx.ModelProto") -> "onnx.ModelProto":
    """half_weights undone, in place: each Cast of a float16 initializer -> a float32 initializer of the
    Cast's output name (holding the same, float16-rounded values); returns m. A float32 graph is unchanged."""
    import onnx
    from onnx import numpy_helper
    g = m.graph
    halves = {i.name: i for i in g.initializer if i.data_type == onnx.TensorProto.FLOAT16}
    casts = [n for n in g.node if n.op_type == "Cast" and len(n.input) == 1 and n.input[0] in halves]
    for node in casts:
        half = halves.pop(node.input[0])
        half.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(half).astype(np.float32), node.output[0]))
        g.node.remove(node)
    return m


def storage_hash(weights_hash: str, anchor_weights: str) -> str:
    """The model hash of an export (16 hex): the trained model's hash (training/export.py: model_hash), and
    for float16 anchor weights a hash derived from it, since its anchor embeddings differ in the last bits
    and the hash keys the embeddings cached in a prior bundle."""
    if anchor_weights not in WEIGHT_TYPES:
        raise ValueError(f"anchor_weights {anchor_weights!r}: one of {WEIGHT_TYPES}")
    if anchor_weights == "float32":
        return weights_hash
    return hashlib.sha256(f"{weights_hash}:anchor_weights={anchor_weights}".encode()).hexdigest()[:16]
