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
    name, in place; returns m. Initializers also listed as graph inputs (overridable, old IR style) stay
    as they are, and so, being float16, do those already halved."""
    import onnx
    from onnx import helper, numpy_helper
    g = m.graph
    inputs = {i.name for i in g.input}
    casts = []
    for init in g.initializer:
        if init.data_type != onnx.TensorProto.FLOAT or np.prod(init.dims) < MIN_SIZE or init.name in inputs:
            continue
        name = init.name
        init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init).astype(np.float16), name + SUFFIX))
        casts.append(helper.make_node("Cast", [name + SUFFIX], [name], to=onnx.TensorProto.FLOAT))
    for i, node in enumerate(casts):   # first: a graph's nodes are in topological order
        g.node.insert(i, node)
    return m


def full_weights(m: "onnx.ModelProto") -> "onnx.ModelProto":
    """half_weights undone, in place: each Cast it wrote (a float16 initializer NAME + SUFFIX, read by that
    Cast alone, to float32 as NAME) -> a float32 initializer NAME holding the same, float16-rounded values;
    returns m. Every other node and initializer (a float32 graph, a model's own Casts) is left as it is."""
    import onnx
    from onnx import numpy_helper
    g = m.graph
    halves = {i.name: i for i in g.initializer if i.data_type == onnx.TensorProto.FLOAT16 and i.name.endswith(SUFFIX)}
    readers: dict[str, int] = {}
    for node in g.node:
        for name in node.input:
            readers[name] = readers.get(name, 0) + 1
    outputs = {o.name for o in g.output}
    ours = [n for n in g.node if n.op_type == "Cast" and len(n.input) == 1 and n.input[0] in halves
            and readers[n.input[0]] == 1 and n.input[0] not in outputs
            and n.output[0] == n.input[0][:-len(SUFFIX)]
            and any(a.name == "to" and a.i == onnx.TensorProto.FLOAT for a in n.attribute)]
    for node in ours:
        half = halves.pop(node.input[0])
        half.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(half).astype(np.float32), node.output[0]))
        g.node.remove(node)
    return m


def check_weight_type(weights: str) -> None:
    """GablError unless `weights` is one of WEIGHT_TYPES."""
    if weights not in WEIGHT_TYPES:
        from gabl_core.errors import GablError
        raise GablError(f"anchor weights {weights!r} are not a storage type",
                        f"pass --anchor-weights (anchor_weights=) {' or '.join(WEIGHT_TYPES)}")


def storage_hash(weights_hash: str, anchor_weights: str) -> str:
    """The model hash of an export (16 hex): the trained model's hash (training/export.py: model_hash), and
    for float16 anchor weights a hash derived from it, since its anchor embeddings differ in the last bits
    and the hash keys the embeddings cached in a prior bundle."""
    check_weight_type(anchor_weights)
    if anchor_weights == "float32":
        return weights_hash
    return hashlib.sha256(f"{weights_hash}:anchor_weights={anchor_weights}".encode()).hexdigest()[:16]
