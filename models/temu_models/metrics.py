"""The seeds' metrics (R2 §3): accuracy, precision, recall, F1, loss, and the
confusion counts of their tables; plus the split's oracle accuracy from the
simulator, beside every model's."""

from __future__ import annotations

import numpy as np
import torch

from .data import Dataset


def confusion(labels: np.ndarray, pred: np.ndarray) -> dict[str, int]:
    labels = labels.astype(bool)
    pred = pred.astype(bool)
    return {
        "tp": int(np.sum(pred & labels)),
        "fp": int(np.sum(pred & ~labels)),
        "tn": int(np.sum(~pred & ~labels)),
        "fn": int(np.sum(~pred & labels)),
    }


def scores(labels: np.ndarray, logits: np.ndarray, threshold: float = 0.5) -> dict[str, float]:
    p = 1.0 / (1.0 + np.exp(-logits))
    pred = p >= threshold
    c = confusion(labels, pred)
    n = max(len(labels), 1)
    precision = c["tp"] / (c["tp"] + c["fp"]) if c["tp"] + c["fp"] else 0.0
    recall = c["tp"] / (c["tp"] + c["fn"]) if c["tp"] + c["fn"] else 0.0
    f1 = 2 * c["tp"] / (2 * c["tp"] + c["fp"] + c["fn"]) if c["tp"] + c["fp"] + c["fn"] else 0.0
    loss = float(torch.nn.functional.binary_cross_entropy_with_logits(
        torch.from_numpy(logits.astype(np.float64)), torch.from_numpy(labels.astype(np.float64))))
    return {
        "n": len(labels),
        "loss": loss,
        "accuracy": (c["tp"] + c["tn"]) / n,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "pred_1": int(pred.sum()),
        "pred_0": int((~pred).sum()),
        **c,
    }


def oracle_accuracy(ds: Dataset, column: str = "oracle_p_unstable") -> float | None:
    """Accuracy of the simulator's full-information oracle (P(unstable | hidden physics) ≥ 0.5) on the split;
    None without oracle."""
    p = ds.meta.get(column)
    if p is None:
        return None
    known = np.array([v is not None for v in p])
    if not known.any():
        return None
    pred = np.array([float(v) for v in p[known]]) >= 0.5
    return float(np.mean(pred == ds.labels[known].astype(bool)))


def observable_oracle_accuracy(ds: Dataset) -> float | None:
    """Accuracy of the simulator's observable oracle (friction and actual grip force redrawn from their priors
    in each rollout: what a model reading every sensor perfectly could know); None without it."""
    return oracle_accuracy(ds, "observable_oracle_p_unstable")


@torch.no_grad()
def predict(model, ds: Dataset, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(slip logits [N], probe logits [N, M]) of a dataset."""
    model.eval()
    outs, probes = [], []
    for s in range(0, len(ds), batch):
        sl = slice(s, s + batch)
        inputs = {n: torch.from_numpy(np.ascontiguousarray(ds.inputs[n][sl])) for n in model.modalities}
        masks = {n: torch.from_numpy(np.ascontiguousarray(ds.masks[n][sl])) for n in model.modalities}
        o, p = model(inputs, masks)
        outs.append(o.numpy())
        probes.append(p.numpy())
    return np.concatenate(outs), np.concatenate(probes)


def evaluate(model, ds: Dataset) -> dict:
    logits, _ = predict(model, ds)
    out = scores(ds.labels, logits)
    out["oracle_accuracy"] = oracle_accuracy(ds)
    out["observable_oracle_accuracy"] = observable_oracle_accuracy(ds)
    return out
