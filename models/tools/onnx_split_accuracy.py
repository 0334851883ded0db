"""A shipped ONNX model on one split of a `temu dataset build` folder (either layout), in ONNX Runtime:
accuracy and confusion at p >= 0.5, and the dataset's sha256.

    .venv/bin/python models/tools/onnx_split_accuracy.py DATASET models/default/temu-default.onnx [--rule objects] [--part test]

With two datasets (`--same-as OTHER`) it first checks that both load to identical arrays (inputs, masks,
labels, splits) — e.g. the rows and the frames layout of one archive.
"""

import argparse
import json

import numpy as np
import onnxruntime as ort

from temu_models import data


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("model")
    ap.add_argument("--rule", default="objects")
    ap.add_argument("--part", default="test")
    ap.add_argument("--same-as", help="another dataset folder that must load to the same arrays")
    a = ap.parse_args()
    ds = data.load(a.dataset)
    if a.same_as:
        other = data.load(a.same_as)
        assert len(ds) == len(other), (len(ds), len(other))
        for n in ds.inputs:
            assert np.array_equal(ds.inputs[n], other.inputs[n]), f"input {n} differs"
            assert np.array_equal(ds.masks[n], other.masks[n]), f"mask {n} differs"
        assert np.array_equal(ds.labels, other.labels)
        assert all(np.array_equal(ds.splits[r], other.splits[r]) for r in ds.splits)
        print(f"{a.dataset} and {a.same_as}: {len(ds)} windows, identical inputs, masks, labels and splits")
    sess = ort.InferenceSession(a.model, providers=["CPUExecutionProvider"])
    part = ds.split(a.rule, a.part)
    feed = {i.name: (part.masks[i.name[:-5]] if i.name.endswith("_mask") else part.inputs[i.name]) for i in sess.get_inputs()}
    logits = [float(np.asarray(sess.run(["slip_logit"], {k: v[i : i + 1] for k, v in feed.items()})[0]).reshape(-1)[0]) for i in range(len(part))]
    pred = (1 / (1 + np.exp(-np.asarray(logits))) >= 0.5).astype(int)
    y = part.labels.astype(int)
    tp, fp = int(((pred == 1) & (y == 1)).sum()), int(((pred == 1) & (y == 0)).sum())
    tn, fn = int(((pred == 0) & (y == 0)).sum()), int(((pred == 0) & (y == 1)).sum())
    print(json.dumps({"dataset_sha256": ds.hash, "split": f"{a.rule}/{a.part}", "n": len(part), "accuracy": (tp + tn) / len(part), "tp": tp, "fp": fp, "tn": tn, "fn": fn}))


if __name__ == "__main__":
    main()
