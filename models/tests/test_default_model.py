"""The shipped default model is what the inference service expects: its metadata carries the window spec,
modality order, input shapes, dataset means and test metrics, and ONNX Runtime runs it at any batch size."""

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from temu_models.export import read_metadata

MODEL = Path(__file__).resolve().parents[1] / "default" / "temu-default.onnx"


def test_metadata_is_complete():
    meta = read_metadata(MODEL)
    for key in ("temu.window_spec", "temu.spec_id", "temu.modalities", "temu.input_shapes", "temu.dataset_means",
                "temu.outputs", "temu.model_name", "temu.model_version", "temu.test_metrics", "temu.run_config",
                "temu.dataset_hash"):
        assert meta.get(key), key
    spec = json.loads(meta["temu.window_spec"])
    assert spec["format"] == "temu-window-spec" and spec["normalization"] is not None
    mods = json.loads(meta["temu.modalities"])
    assert mods == ["tactile", "rgb", "ft", "proprio"]
    shapes = json.loads(meta["temu.input_shapes"])
    means = json.loads(meta["temu.dataset_means"])
    for m in mods:
        assert shapes[m][0] == spec["timesteps"]
        assert means[m]["shape"] == shapes[m][1:] and len(means[m]["values"]) == int(np.prod(shapes[m][1:]))
    metrics = json.loads(meta["temu.test_metrics"])["test"]
    assert metrics["tp"] + metrics["fp"] + metrics["tn"] + metrics["fn"] == metrics["n"]
    assert 0.5 < metrics["accuracy"] <= metrics["oracle_accuracy"] + 0.05
    assert metrics["observable_oracle_accuracy"] <= metrics["oracle_accuracy"] + 0.05


def test_runs_in_onnx_runtime_at_any_batch_size():
    meta = read_metadata(MODEL)
    shapes = json.loads(meta["temu.input_shapes"])
    sess = ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    assert names == [n for m in json.loads(meta["temu.modalities"]) for n in (m, f"{m}_mask")]
    rng = np.random.default_rng(0)
    for b in (1, 5):
        feeds = {}
        for m, shape in shapes.items():
            feeds[m] = rng.random((b, *shape), dtype=np.float32)
            feeds[f"{m}_mask"] = np.ones((b, shape[0]), np.float32)
        feeds["rgb_mask"][:, :] = 0.0  # a dead camera still gives finite predictions
        slip, probes = sess.run(["slip_logit", "probe_logits"], feeds)
        assert slip.shape == (b,) and probes.shape == (b, len(shapes))
        assert np.isfinite(slip).all() and np.isfinite(probes).all()
