"""ONNX export for the Rust inference service, with everything it needs in the
model's metadata, and a PyTorch ↔ ONNX Runtime parity check.

Interface of an exported model (opset 20, dynamic batch):

- inputs, in modality order (`temu_models.INPUT_ORDER`): `<name>` float32
  `[B, *shape]` and `<name>_mask` float32 `[B, T]` for each modality;
- outputs: `slip_logit` float32 `[B]`, `probe_logits` float32 `[B, M]`
  (probe m predicts slip from modality m alone).

Metadata (`metadata_props`, all strings; JSON where structured):

| key | value |
|---|---|
| `temu.window_spec` | the window spec JSON the model was trained on (with its normalisation) |
| `temu.spec_id` | that spec's id (what windows carry) |
| `temu.modalities` | JSON list, the input order |
| `temu.input_shapes` | JSON {name: [T, …]} (without the batch axis) |
| `temu.dataset_means` | JSON {name: {"shape": [...], "values": [...]}}: per-modality dataset mean of one timestep, for degraded-mode imputation |
| `temu.outputs` | JSON ["slip_logit", "probe_logits"] |
| `temu.model_name`, `temu.model_version` | identity |
| `temu.test_metrics` | JSON metrics on the test split (and the split's oracle accuracy) |
| `temu.run_config` | JSON run config (model + train) |
| `temu.dataset_hash` | sha256 of the training dataset |
| `temu.task` | only when exported with `task`: `onset` for the slip-onset model (`temu_models.onset`); absent = the default predictive task |
| `temu.alert_threshold` | only when exported with `alert_threshold`: the probability (`sigmoid(slip_logit)`) at or above which the service alerts, a decimal string in (0, 1) (`"0.735000"`) |

`extra_metadata` adds further string keys (not any of the keys above).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import ConfigError
from .data import Dataset
from .models import ExportWrapper, lift_buffers, lift_delay, log_offsets

OUTPUTS = ("slip_logit", "probe_logits")


def batch_tensors(ds: Dataset, names: list[str], idx: np.ndarray) -> list[torch.Tensor]:
    out = []
    for n in names:
        out.append(torch.from_numpy(np.ascontiguousarray(ds.inputs[n][idx])))
        out.append(torch.from_numpy(np.ascontiguousarray(ds.masks[n][idx])))
    return out


def _export_onnx(model: nn.Module, example: list[torch.Tensor], path: Path) -> None:
    wrapper = ExportWrapper(model).eval()
    batch = torch.export.Dim("batch", min=1, max=65536)
    # `forward(*args)`: one positional group holding every tensor.
    dynamic_shapes = (tuple({0: batch} for _ in example),)
    input_names = wrapper.input_names()
    torch.backends.mha.set_fastpath_enabled(False)
    with torch.no_grad():
        torch.onnx.export(
            wrapper,
            tuple(example),
            str(path),
            dynamo=True,
            opset_version=20,
            input_names=input_names,
            output_names=list(OUTPUTS),
            dynamic_shapes=dynamic_shapes,
            external_data=False,
        )


def parity(model: nn.Module, path: Path, ds: Dataset, batch_sizes=(1, 7), tol: float = 1e-4) -> float:
    """Max |PyTorch − ONNX Runtime| over both outputs at the given batch sizes;
    raises if it exceeds `tol`."""
    import onnxruntime as ort

    names = list(model.modalities)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    rng = np.random.default_rng(0)
    for b in batch_sizes:
        idx = rng.choice(len(ds), size=b, replace=len(ds) < b)
        tensors = batch_tensors(ds, names, idx)
        with torch.no_grad():
            want = [t.numpy() for t in ExportWrapper(model).eval()(*tensors)]
        feeds = {i.name: t.numpy() for i, t in zip(sess.get_inputs(), tensors)}
        got = sess.run(list(OUTPUTS), feeds)
        for w, g in zip(want, got):
            if w.shape != g.shape:
                raise RuntimeError(f"ONNX output shape {g.shape} != PyTorch {w.shape} at batch {b}")
            worst = max(worst, float(np.max(np.abs(w - g))) if w.size else 0.0)
    if worst > tol:
        raise RuntimeError(f"ONNX Runtime and PyTorch disagree by {worst:.3g} (> {tol})")
    return worst


def _check_embedded_normalisation(model: nn.Module, ds: Dataset) -> None:
    """A model with `log_inputs` carries the normalisation it was trained with; the spec embedded beside it is what
    the live windowing standardises with, so the two must agree (else its log channels are of wrong raw values)."""
    for m in getattr(getattr(model, "cfg", None), "log_inputs", None) or []:
        want = log_offsets(m, ds.spec.get("normalization") or {}, int(ds.inputs[m].shape[-1]))
        have = getattr(model, f"log_offset_{m}").detach().cpu()
        if not torch.allclose(have, want, rtol=1e-5, atol=1e-6):
            raise ValueError(f"model.log_inputs: the model's {m!r} normalisation is not the one of {ds.root}'s spec "
                             f"(normalised for {ds.normalized_for!r}): export with the dataset it was trained on")
    if getattr(getattr(model, "cfg", None), "lift", False):
        try:
            want = lift_buffers(ds.spec.get("normalization") or {}, int(ds.inputs["ft"].shape[-1]),
                                int(ds.inputs["proprio"].shape[-1]), margin=bool(model.cfg.margin))
        except ConfigError as err:
            raise ValueError(f"{err} ({ds.root}'s spec): export with the dataset it was trained on") from None
        for name, w in want.items():
            have = getattr(model, name).detach().cpu()
            if have.shape != w.shape or not torch.allclose(have, w, rtol=1e-5, atol=1e-6):
                raise ValueError(f"model.lift: the model's {name} is not of {ds.root}'s spec (normalised for "
                                 f"{ds.normalized_for!r}): export with the dataset it was trained on")
        if model.lift_delay != lift_delay(ds.spec.get("timestep_ns")):
            raise ValueError(f"model.lift: the model reads the lift {model.lift_delay} timesteps after the closing; "
                             f"{ds.root}'s spec has another timestep ({ds.spec.get('timestep_ns')} ns)")


def export(
    model: nn.Module,
    ds: Dataset,
    path: str | Path,
    *,
    name: str,
    version: str,
    metrics: dict | None = None,
    run_config: dict | None = None,
    task: str | None = None,
    alert_threshold: float | None = None,
    extra_metadata: dict[str, str] | None = None,
) -> dict:
    """Exports `model` (trained on `ds`'s spec) to `path` with metadata and
    checks parity. Returns {"parity_max_abs": …, "path": …}. `task`,
    `alert_threshold` and `extra_metadata` add metadata keys only when given
    (the default model's export is unchanged without them)."""
    import onnx

    if alert_threshold is not None and not 0.0 < float(format_threshold(alert_threshold)) < 1.0:
        raise ValueError(f"alert_threshold {alert_threshold} is not in (0, 1) at six decimals")

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    names = list(model.modalities)
    missing = [n for n in names if n not in ds.inputs]
    if missing:
        raise ValueError(f"dataset {ds.root} lacks the model's modalities {missing}")
    _check_embedded_normalisation(model, ds)
    example = batch_tensors(ds, names, np.arange(min(3, len(ds))) if len(ds) >= 2 else np.array([0, 0]))
    tmp = path.with_suffix(".onnx.inprogress")
    _export_onnx(model, example, tmp)
    proto = onnx.load(str(tmp))
    means = ds.means()
    meta = {
        "temu.window_spec": json.dumps(ds.spec, sort_keys=True),
        "temu.spec_id": ds.info.get("spec_id", ""),
        "temu.modalities": json.dumps(names),
        "temu.input_shapes": json.dumps({n: list(ds.inputs[n].shape[1:]) for n in names}),
        "temu.dataset_means": json.dumps(
            {n: {"shape": list(means[n].shape), "values": [float(v) for v in means[n].ravel()]} for n in names}
        ),
        "temu.outputs": json.dumps(list(OUTPUTS)),
        "temu.model_name": name,
        "temu.model_version": version,
        "temu.test_metrics": json.dumps(metrics or {}, sort_keys=True),
        "temu.run_config": json.dumps(run_config or {}, sort_keys=True),
        "temu.dataset_hash": ds.hash,
    }
    if task is not None:
        meta["temu.task"] = str(task)
    if alert_threshold is not None:
        meta["temu.alert_threshold"] = format_threshold(alert_threshold)
    for k, v in (extra_metadata or {}).items():
        if k in meta or k in ("temu.task", "temu.alert_threshold"):
            raise ValueError(f"extra_metadata: {k!r} is a key export() writes itself (pass task / alert_threshold)")
        meta[str(k)] = str(v)
    del proto.metadata_props[:]
    for k, v in meta.items():
        p = proto.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(proto, str(tmp))
    worst = parity(model, tmp, ds)
    tmp.replace(path)
    return {"parity_max_abs": worst, "path": str(path)}


def format_threshold(thr: float) -> str:
    """The decimal string `temu.alert_threshold` carries: six decimals, no exponent (`0.735000`)."""
    return f"{float(thr):.6f}"


def read_metadata(path: str | Path) -> dict[str, str]:
    import onnx

    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
