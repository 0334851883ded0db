"""What the model tools share: an archive's windows built with a model's own spec, scored by ONNX Runtime."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from temu_models import data  # noqa: E402
from temu_models.export import read_metadata  # noqa: E402


def check_built_from(ds_dir: Path, archive: Path) -> None:
    """Refuses a work dataset built from another archive than `archive` (it would be reused silently)."""
    built_from = json.loads((ds_dir / "dataset.json").read_text()).get("archive")
    if built_from is not None and Path(built_from).resolve() != Path(archive).resolve():
        raise SystemExit(f"{ds_dir} was built from {built_from}, not {archive}: remove it (or use another --out)")


def model_dataset(archive: Path, model: Path, work: Path, temu: str, sliding: bool, load: bool = True):
    """`archive`'s windows (decision, plus sliding when asked) built under `work/dataset` with the model's spec
    (`temu model spec`, its normalisation included), reused when already there; loaded (the sliding windows when
    asked, else the decision ones) unless `load` is false."""
    work.mkdir(parents=True, exist_ok=True)
    spec = work / "spec.json"
    spec.write_text(subprocess.run([temu, "model", "spec", str(model)], check=True, capture_output=True, text=True).stdout)
    ds_dir = work / "dataset"
    if (ds_dir / "dataset.json").is_file():
        if json.loads((ds_dir / "spec.json").read_text()) != json.loads(spec.read_text()):
            raise SystemExit(f"{ds_dir} was built with another window spec than {model}'s: remove it (or use another --out)")
        check_built_from(ds_dir, archive)
    if not (ds_dir / "dataset.json").is_file():
        cmd = [temu, "dataset", "build", "--archive", str(archive), "--spec", str(spec), "--out", str(ds_dir), "--seed", "0"]
        subprocess.run(cmd + (["--sliding"] if sliding else []), check=True)
    if not load:
        return None
    return data.load(ds_dir, kinds=("sliding",) if sliding else ("decision",))


def onnx_p(model: Path, ds: "data.Dataset", batch: int = 128) -> np.ndarray:
    """sigmoid(slip_logit) of every window of `ds`, ONNX Runtime on the CPU, in batches."""
    import onnxruntime as ort

    mods = json.loads(read_metadata(model)["temu.modalities"])
    sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    logits = []
    for s in range(0, len(ds), batch):
        feeds = {}
        for m in mods:
            feeds[m] = np.ascontiguousarray(ds.inputs[m][s:s + batch])
            feeds[f"{m}_mask"] = np.ascontiguousarray(ds.masks[m][s:s + batch])
        logits.append(sess.run(["slip_logit"], feeds)[0])
    return 1.0 / (1.0 + np.exp(-np.concatenate(logits)))
