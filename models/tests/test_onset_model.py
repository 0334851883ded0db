"""The shipped slip-onset model is what the inference service expects: `temu.task = onset`, an alert threshold
in (0, 1), the frame-ended window spec it was trained on (tactile and F/T, normalised), test metrics that
add up, and ONNX Runtime runs it at any batch size."""

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from temu_models.export import read_metadata

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "onset" / "temu-onset.onnx"


def test_metadata_names_the_task_threshold_and_spec():
    meta = read_metadata(MODEL)
    assert meta["temu.task"] == "onset"
    thr = float(meta["temu.alert_threshold"])
    assert 0.0 < thr < 1.0
    spec = json.loads(meta["temu.window_spec"])
    shipped = json.loads((ROOT / "onset" / "spec.json").read_text())
    assert spec["ends"] == {"rule": "frames", "stream": "tactile"} and spec["normalization"] is not None
    # The shipped spec file is the model's, less the normalisation the builder computed.
    assert {k: v for k, v in spec.items() if k != "normalization"} == {k: v for k, v in shipped.items() if k != "normalization"}
    assert json.loads(meta["temu.modalities"]) == ["tactile", "ft"]
    m = json.loads(meta["temu.test_metrics"])
    assert m["task"] == "onset" and abs(m["threshold"]["thr"] - thr) < 1e-6
    ev = m["test"]["events"]
    assert 0 <= ev["detected"] <= ev["episodes"]["unstable"] and ev["episodes"]["stable"] > 0


def test_runs_in_onnx_runtime_at_any_batch_size():
    meta = read_metadata(MODEL)
    shapes = json.loads(meta["temu.input_shapes"])
    sess = ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    for b in (1, 6):
        feeds = {}
        for m, shape in shapes.items():
            feeds[m] = rng.standard_normal((b, *shape), dtype=np.float32)
            feeds[f"{m}_mask"] = np.ones((b, shape[0]), np.float32)
        feeds["ft_mask"][:, :] = 0.0  # a dead F/T sensor still gives finite predictions
        slip, probes = sess.run(["slip_logit", "probe_logits"], feeds)
        assert slip.shape == (b,) and probes.shape == (b, 2) and np.isfinite(slip).all()
