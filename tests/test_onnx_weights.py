"""How exported graphs store their weights (training/onnx_weights.py), and the shipped folder's storage."""
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from training.onnx_weights import SUFFIX, full_weights, half_weights

ort = pytest.importorskip("onnxruntime")
SHIPPED = Path(__file__).resolve().parents[1] / "gabl_core" / "models" / "realtime"


def graph(extra_nodes=(), extra_inits=(), w_as_input=False, extra_outputs=()) -> onnx.ModelProto:
    """y = x @ w + b, w [4, 4] and b [4] float32 initializers (plus what the caller adds)."""
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(size=(4, 4)).astype(np.float32), "w")
    b = numpy_helper.from_array(rng.normal(size=(4, 4)).astype(np.float32), "b")
    nodes = [helper.make_node("MatMul", ["x", "w"], ["xw"]), helper.make_node("Add", ["xw", "b"], ["y"]), *extra_nodes]
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])]
    if w_as_input:   # an overridable initializer (old IR style): also a graph input
        inputs.append(helper.make_tensor_value_info("w", TensorProto.FLOAT, [4, 4]))
    outputs = [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])]
    outputs += [helper.make_tensor_value_info(name, kind, [4, 4]) for name, kind in extra_outputs]
    g = helper.make_graph(nodes, "g", inputs, outputs, [w, b, *extra_inits])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def run(m: onnx.ModelProto, x: np.ndarray) -> np.ndarray:
    return ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(["y"], {"x": x})[0]


def test_half_then_full_is_the_float16_rounded_graph():
    x = np.ones((1, 4), np.float32)
    m = graph()
    ref = run(m, x)
    half = half_weights(graph())
    assert {i.name: i.data_type for i in half.graph.initializer} == {"w" + SUFFIX: TensorProto.FLOAT16,
                                                                      "b" + SUFFIX: TensorProto.FLOAT16}
    assert np.allclose(run(half, x), ref, atol=1e-2) and not np.array_equal(run(half, x), ref)
    again = half_weights(half)   # halving twice changes nothing
    assert [n.op_type for n in again.graph.node].count("Cast") == 2
    full = full_weights(half)
    assert {i.name: i.data_type for i in full.graph.initializer} == {"w": TensorProto.FLOAT, "b": TensorProto.FLOAT}
    assert [n.op_type for n in full.graph.node] == ["MatMul", "Add"]
    np.testing.assert_array_equal(run(full, x), run(half_weights(graph()), x))


def test_full_weights_leaves_what_half_weights_did_not_write():
    """A model's own float16 constant read by two nodes, and its own Cast of it to another type, stay."""
    own = numpy_helper.from_array(np.arange(16, dtype=np.float16).reshape(4, 4), "c" + SUFFIX)
    nodes = [helper.make_node("Cast", ["c" + SUFFIX], ["c_int"], to=TensorProto.INT64),
             helper.make_node("Cast", ["c" + SUFFIX], ["c"], to=TensorProto.FLOAT)]
    m = full_weights(graph(nodes, [own], extra_outputs=[("c_int", TensorProto.INT64), ("c", TensorProto.FLOAT)]))
    assert sum(n.op_type == "Cast" for n in m.graph.node) == 2
    assert {i.name: i.data_type for i in m.graph.initializer}["c" + SUFFIX] == TensorProto.FLOAT16
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    assert sess.run(["c_int"], {"x": np.ones((1, 4), np.float32)})[0].dtype == np.int64


def test_half_weights_skips_initializers_that_are_graph_inputs():
    m = half_weights(graph(w_as_input=True))
    names = {i.name: i.data_type for i in m.graph.initializer}
    assert names == {"w": TensorProto.FLOAT, "b" + SUFFIX: TensorProto.FLOAT16}
    run(m, np.ones((1, 4), np.float32))   # a valid graph: no name defined twice


def test_the_shipped_folder_stores_its_anchor_weights_as_float16_within_30_mb():
    files = [f for f in SHIPPED.iterdir() if f.is_file()]
    assert sum(f.stat().st_size for f in files) < 30e6
    info = json.loads((SHIPPED / "model.json").read_text())
    assert info["anchor_weights"] == "float16"
    for name in ("anchor_encoder.onnx", "frame_step.onnx"):
        meta = {p.key: p.value for p in onnx.load(str(SHIPPED / name), load_external_data=False).metadata_props}
        assert meta["anchor_weights"] == "float16" and meta["model_hash"] == info["model_hash"]
        assert json.loads(meta["model_conf"]) == info["model_conf"]
    kinds = {i.data_type for i in onnx.load(str(SHIPPED / "anchor_encoder.onnx")).graph.initializer
             if np.prod(i.dims) >= 16}
    assert kinds == {TensorProto.FLOAT16}
