"""A TEMU dataset is readable with pyarrow + numpy alone, with the documented tensor layout."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

TEMU = os.environ.get("TEMU_BIN", "temu")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    archive, out = root / "archive", root / "dataset"
    subprocess.run([TEMU, "sim", "--episodes", "6", "--seed", "4", "--out", str(archive)], check=True)
    subprocess.run([TEMU, "dataset", "build", "--archive", str(archive), "--out", str(out), "--seed", "1"], check=True)
    return archive, out


def test_tensors_reshape_to_the_documented_layout(built):
    _, out = built
    info = json.loads((out / "dataset.json").read_text())
    spec = json.loads((out / "spec.json").read_text())
    table = pq.read_table(out / "windows")
    assert table.schema.metadata[b"temu.window_spec"]
    T = spec["timesteps"]
    for name, shape in info["inputs"].items():
        x = table[name].combine_chunks().values.to_numpy().reshape(-1, *shape)
        mask = table[name + "_mask"].combine_chunks().values.to_numpy().reshape(-1, T)
        assert x.shape == (table.num_rows, *shape) and shape[0] == T
        assert x.dtype == np.float32 and np.isfinite(x).all()
        assert (x[mask == 0] == 0).all(), "masked timesteps hold zeros"
    tactile = info["inputs"]["tactile"]
    assert tactile[1] == 3 * spec["images"]["tactile"]["frames"]
    rgb = table["rgb"].combine_chunks().values.to_numpy()
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0, "camera pixels are /255"
    # ft is standardised with the training split's statistics stored in the spec.
    assert spec["normalization"] is not None and len(spec["normalization"]["ft_mean"]) == 6


def test_one_decision_window_per_labelled_episode(built):
    archive, out = built
    table = pq.read_table(out / "windows")
    eps = ds.dataset(archive / "episodes", format="parquet", partitioning="hive").to_table().to_pylist()
    labelled = {e["episode"]: e for e in eps if e["unstable"] is not None}
    rows = [r for r in table.select(["episode", "end_ns", "kind", "label", "split_random", "split_objects", "split_poses"]).to_pylist()]
    decision = [r for r in rows if r["kind"] == "decision"]
    assert sorted(r["episode"] for r in decision) == sorted(labelled)
    for r in decision:
        e = labelled[r["episode"]]
        assert r["end_ns"] == e["stability_start_ns"], "the window ends where the stability phase starts"
        assert r["label"] == int(e["unstable"])
        assert {r["split_random"], r["split_objects"], r["split_poses"]} <= {"train", "val", "test"}
    info = json.loads((out / "dataset.json").read_text())
    assert info["summary"]["episodes_excluded"] == len(eps) - len(labelled)
