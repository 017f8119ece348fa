"""ONNX export: the contract's names, shapes and metadata; onnxruntime agrees with torch over 100 frames."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gabl_core.errors import GablError
from gabl_core.model.gabl import GABL
from gabl_core.model.presets import get_preset
from training.export import ANCHOR_INPUTS, STEP_INPUTS, STEP_OUTPUTS, export_model

ort = pytest.importorskip("onnxruntime")
META_KEYS = {"gabl_version", "preset", "input_size", "depth_size", "intrinsics", "depth_intrinsics", "embed_dim",
             "window", "num_layers", "kv_heads", "head_dim", "model_hash", "pose_scale"}


@pytest.fixture(scope="module", params=[False, True], ids=["paper_heads", "skip_rgb"])
def exported(tmp_path_factory, request):
    torch.manual_seed(0)
    model = GABL(get_preset("tiny", skip_rgb=request.param)).eval()
    out = export_model(model, tmp_path_factory.mktemp("m") / "tiny_model", anchor_weights="float32")
    return model, out


def session(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def test_contract_names_and_metadata(exported):
    model, out = exported
    a, s = session(out / "anchor_encoder.onnx"), session(out / "frame_step.onnx")
    assert [i.name for i in a.get_inputs()] == ANCHOR_INPUTS
    assert [i.name for i in s.get_inputs()] == STEP_INPUTS
    assert [o.name for o in s.get_outputs()] == STEP_OUTPUTS
    for sess in (a, s):
        meta = sess.get_modelmeta().custom_metadata_map
        assert META_KEYS <= set(meta)
        c = model.conf
        assert meta["input_size"] == f"{c.input_size},{c.input_size}" and meta["window"] == str(c.transformer.window)
        assert json.loads(meta["intrinsics"])["width"] == c.input_size
        assert json.loads(meta["pose_scale"])["fine_mm"] == 10.0
        assert meta["fine_frame"] == c.fine_frame == "reference"
    assert a.get_modelmeta().custom_metadata_map["model_hash"] == s.get_modelmeta().custom_metadata_map["model_hash"]
    assert not list(out.parent.glob(".*partial*"))


def test_onnxruntime_matches_torch_over_100_frames(exported):
    model, out = exported
    c = model.conf
    rng = np.random.default_rng(0)
    K = 20  # another K than at export: the anchor axis is dynamic
    adj = np.zeros((K, K), np.float32)
    adj[np.arange(K - 1), np.arange(1, K)] = 1
    adj += adj.T
    depth = (rng.uniform(0, 40, (K, 1, c.depth_size, c.depth_size)) * (rng.random((K, 1, 1, 1)) > 0.1)).astype(np.float32)
    pose = rng.normal(size=(K, 9)).astype(np.float32)
    emb_ort = session(out / "anchor_encoder.onnx").run(None, {"anchor_depth": depth, "anchor_pose": pose, "adjacency": adj})[0]
    with torch.no_grad():
        emb = model.encode_anchors(torch.from_numpy(depth), torch.from_numpy(pose), torch.from_numpy(adj))
    np.testing.assert_allclose(emb_ort, emb.numpy(), atol=1e-4, rtol=1e-4)
    step = session(out / "frame_step.onnx")
    pk = np.zeros(model.transformer.cache_shape(), np.float32)
    pv = pk.copy()
    tk, tv = torch.from_numpy(pk), torch.from_numpy(pv)
    agree = 0
    for t in range(100):
        rgb = rng.random((1, 3, c.input_size, c.input_size), dtype=np.float32)
        o = step.run(None, {"rgb": rgb, "anchor_embedding": emb_ort, "past_key": pk, "past_value": pv,
                            "position": np.array([t], np.int64)})
        with torch.no_grad():
            r = model.step(torch.from_numpy(rgb), emb, tk, tv, torch.tensor([t]))
        for name, a, b in zip(STEP_OUTPUTS, o, r):
            if name == "anchor_index":
                agree += int(a[0] == int(b[0]))
                continue
            np.testing.assert_allclose(a, b.numpy(), atol=2e-4, rtol=1e-3, err_msg=f"{name} at frame {t}")
        pk, pv, tk, tv = o[-2], o[-1], r[-2], r[-1]
        assert o[0].shape == (K,) and o[2].shape == (9,) and o[-1].shape == model.transformer.cache_shape()
    assert agree >= 98  # argmax may flip only on near ties


def test_float16_anchor_weights_halve_the_file_and_keep_the_embedding(exported, tmp_path):
    """The default export stores the anchor encoder's weights as float16: half the file, the embedding within
    float16 rounding, a model hash of its own (it keys cached embeddings); the frame step is untouched."""
    import onnx

    from training.export import model_hash
    from training.onnx_weights import full_weights, storage_hash
    model, full = exported
    half = export_model(model, tmp_path / "half")
    a, b = (p / "anchor_encoder.onnx" for p in (full, half))
    assert b.stat().st_size < 0.6 * a.stat().st_size
    rng = np.random.default_rng(3)
    K, c = 12, model.conf
    adj = np.zeros((K, K), np.float32)
    adj[np.arange(K - 1), np.arange(1, K)] = 1
    adj += adj.T
    feeds = {"anchor_depth": rng.uniform(0, 40, (K, 1, c.depth_size, c.depth_size)).astype(np.float32),
             "anchor_pose": rng.normal(size=(K, 9)).astype(np.float32), "adjacency": adj}
    ea, eb = (session(p).run(None, feeds)[0] for p in (a, b))
    assert not np.array_equal(ea, eb) and np.abs(ea - eb).max() < 2e-3 * np.abs(ea).max()
    metas = [session(p).get_modelmeta().custom_metadata_map for p in (a, b, half / "frame_step.onnx")]
    assert [m["anchor_weights"] for m in metas] == ["float32", "float16", "float16"]
    assert metas[0]["model_hash"] == model_hash(model) != metas[1]["model_hash"] == metas[2]["model_hash"]
    assert metas[1]["model_hash"] == storage_hash(model_hash(model), "float16")
    assert json.loads((half / "model.json").read_text())["anchor_weights"] == "float16"
    ga, gb = (onnx.load(str(p / "frame_step.onnx")).graph for p in (full, half))
    assert ga.SerializeToString() == gb.SerializeToString()
    # full_weights undoes the storage: float32 initializers again, the same function
    restored = full_weights(onnx.load(str(b)))
    assert not any(i.data_type == onnx.TensorProto.FLOAT16 for i in restored.graph.initializer)
    assert [n.op_type for n in restored.graph.node] == [n.op_type for n in onnx.load(str(a)).graph.node]
    rs = ort.InferenceSession(restored.SerializeToString(), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(rs.run(None, feeds)[0], eb, atol=1e-6, rtol=1e-5)
    with pytest.raises(GablError, match="not a storage type"):
        export_model(model, tmp_path / "x", anchor_weights="bfloat16")


def test_export_cli_untrained_and_errors(tmp_path):
    from gabl_core.cli import main
    assert main(["export", "--preset", "tiny", "--untrained", "--out", str(tmp_path / "m")]) == 0
    assert (tmp_path / "m" / "frame_step.onnx").is_file() and (tmp_path / "m" / "anchor_encoder.onnx").is_file()
    assert json.loads((tmp_path / "m" / "model.json").read_text())["anchor_weights"] == "float16"
    assert main(["export", "--preset", "tiny", "--untrained", "--anchor-weights", "float32", "--out", str(tmp_path / "m")]) == 0
    assert json.loads((tmp_path / "m" / "model.json").read_text())["anchor_weights"] == "float32"
    assert main(["export", "--out", str(tmp_path / "x")]) == 2          # neither checkpoint nor --untrained
    assert main(["export", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_groupnorm_setting_exports(tmp_path):
    from gabl_core.model.presets import PRESETS, ModelConf
    d = dict(PRESETS["tiny"])
    d["rgb"] = dict(d["rgb"], norm="group")
    d["depth"] = dict(d["depth"], norm="group")
    torch.manual_seed(1)
    model = GABL(ModelConf.from_dict(d)).eval()
    out = export_model(model, tmp_path / "gn")
    c = model.conf
    x = torch.rand(6, 1, c.depth_size, c.depth_size) * 30
    p, a = torch.randn(6, 9), torch.zeros(6, 6)
    o = session(out / "anchor_encoder.onnx").run(None, {"anchor_depth": x.numpy(), "anchor_pose": p.numpy(), "adjacency": a.numpy()})[0]
    with torch.no_grad():
        np.testing.assert_allclose(o, model.encode_anchors(x, p, a).numpy(), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("switch", ["use_gcn", "use_regressor", "use_tracker", "use_matcher"])
def test_ablation_exports_keep_the_contract(tmp_path, switch):
    """An ablation's export has every contract input and output (the exporter drops unused inputs)."""
    from gabl_core.model.presets import PRESETS, ModelConf
    torch.manual_seed(0)
    model = GABL(ModelConf.from_dict(dict(PRESETS["tiny"], **{switch: False}))).eval()
    out = export_model(model, tmp_path / switch)
    anchor = [i.name for i in session(out / "anchor_encoder.onnx").get_inputs()]
    step = session(out / "frame_step.onnx")
    assert set(ANCHOR_INPUTS) <= set(anchor)
    assert set(STEP_INPUTS) <= {i.name for i in step.get_inputs()}
    assert set(STEP_OUTPUTS) <= {o.name for o in step.get_outputs()}


def test_export_replaces_only_a_model_folder(tmp_path, capsys):
    """--out: a new folder, or one holding only what export writes, is (re)written; a run folder, a
    dataset or a file is refused before the export, and left as it was."""
    from gabl_core.cli import main
    args = ["export", "--preset", "tiny", "--untrained", "--out"]
    model = tmp_path / "m"
    assert main(args + [str(model)]) == 0
    before = sorted(p.name for p in model.iterdir())
    assert "model.json" in before
    assert main(args + [str(model), "--seed", "1"]) == 0          # a model folder is replaced
    assert sorted(p.name for p in model.iterdir()) == before
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"weights")
    (run / "a.onnx").write_bytes(b"x")
    assert main(args + [str(run)]) == 2
    err = capsys.readouterr().err
    assert "not a model folder" in err and "checkpoint.pt" in err
    assert sorted(p.name for p in run.iterdir()) == ["a.onnx", "checkpoint.pt"]
    (tmp_path / "file").write_text("keep")
    for bad, msg in ((tmp_path / "file", "is a file"), (tmp_path / "file" / "sub", "is a file, not a folder")):
        assert main(args + [str(bad)]) == 2
        assert msg in capsys.readouterr().err
    assert (tmp_path / "file").read_text() == "keep"
    # refused before the checkpoint is even read
    assert main(["export", str(tmp_path / "nope.pt"), "--out", str(run)]) == 2
    assert "not a model folder" in capsys.readouterr().err
