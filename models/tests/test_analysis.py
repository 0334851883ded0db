"""The intrinsic metrics on cases computable by hand (R3 §2.1)."""

from pathlib import Path

import numpy as np
import torch
from torch import nn

from temu_models.analysis import ablations, confidence_and_rho, gradcam, impute, insertion_curve, pfs, pixel_fidelity
from temu_models.config import ModelConfig
from temu_models.data import Dataset
from temu_models.metrics import predict, scores
from temu_models.models import build_model

T, C, H, W = 3, 3, 8, 8


def image_dataset(n=24, seed=0) -> Dataset:
    rng = np.random.default_rng(seed)
    labels = (rng.random(n) < 0.4).astype(np.float32)
    tactile = rng.random((n, T, C, H, W), dtype=np.float32) * 0.2
    tactile[labels == 1, :, :, 2:4, 2:4] += 0.8  # slip shows in a 2×2 patch
    ft = rng.normal(size=(n, T, 4, 6)).astype(np.float32)
    inputs = {"tactile": tactile, "ft": ft}
    masks = {k: np.ones((n, T), np.float32) for k in inputs}
    splits = {r: np.array(["test"] * n) for r in ("random", "objects", "poses")}
    meta = {"oracle_p_unstable": np.array([None] * n, dtype=object)}
    info = {"inputs": {"tactile": [T, C, H, W], "ft": [T, 4, 6]}}
    return Dataset(root=Path("."), spec={}, info=info, inputs=inputs, masks=masks, labels=labels, splits=splits, meta=meta)


class PatchModel(nn.Module):
    """slip logit = 12 · (mean of the tactile 2×2 patch − 0.4): exactly those pixels are informative."""

    modalities = ["tactile"]

    def forward(self, inputs, masks):
        x = inputs["tactile"][:, :, :, 2:4, 2:4].mean(dim=(1, 2, 3, 4))
        logit = 12.0 * (x - 0.4)
        return logit, logit[:, None]


class FixedProbes(nn.Module):
    """Returns fixed probe logits, to check s and ρ by hand."""

    modalities = ["tactile", "ft"]

    def __init__(self, probes):
        super().__init__()
        self.p = torch.tensor(probes, dtype=torch.float32)

    def forward(self, inputs, masks):
        b = inputs["tactile"].shape[0]
        return torch.zeros(b), self.p[:b]


def test_rho_for_a_fixed_batch():
    ds = image_dataset(n=4).select(np.arange(4))
    ds.labels[:] = np.array([1, 0, 1, 0], np.float32)
    # probe 0 (tactile): logits 0 → s = 0.5 everywhere; probe 1 (ft): right with p = σ(2) ≈ 0.8808
    probes = [[0.0, 2.0], [0.0, -2.0], [0.0, 2.0], [0.0, -2.0]]
    r = confidence_and_rho(FixedProbes(probes), ds)
    s_ft = 1 / (1 + np.exp(-2.0))
    assert abs(r["tactile"]["s"] - 0.5) < 1e-6 and abs(r["ft"]["s"] - s_ft) < 1e-6
    assert abs(r["tactile"]["rho"] - 0.5 / s_ft) < 1e-5 and abs(r["ft"]["rho"] - s_ft / 0.5) < 1e-5


def test_exact_saliency_scores_a_higher_pfs_than_random():
    ds = image_dataset()
    model = PatchModel()
    i = int(np.flatnonzero(ds.labels == 1)[0])
    window = {"tactile": torch.from_numpy(ds.inputs["tactile"][i : i + 1].copy())}
    masks = {"tactile": torch.ones(1, T)}
    exact = np.zeros((T, H, W))
    exact[:, 2:4, 2:4] = 1.0
    ks, c_exact = insertion_curve(model, window, masks, "tactile", exact, steps=20)
    rng = np.random.default_rng(1)
    random_scores = [pfs(*insertion_curve(model, window, masks, "tactile", rng.random((T, H, W)), steps=20)) for _ in range(5)]
    assert pfs(ks, c_exact) > max(random_scores) and pfs(ks, c_exact) > np.mean(random_scores) + 0.1, (pfs(ks, c_exact), random_scores)
    assert c_exact[0] < 0.5 < c_exact[-1], "blurred start loses the prediction, the full image restores it"


def test_hiding_every_modality_gives_the_constant_prediction():
    ds = image_dataset()
    cfg = ModelConfig(kind="bottleneck", modalities=["tactile", "ft"], embed_dim=8, d_model=8, heads=2, layers=1,
                      ff_dim=16, bottleneck_tokens=2, bottleneck_layers=1)
    torch.manual_seed(0)
    model = build_model(cfg, ds.info["inputs"])
    hidden = impute(ds, ["tactile", "ft"], ds.means())
    logits, _ = predict(model, hidden)
    assert np.allclose(logits, logits[0], atol=1e-6)
    rows = ablations(model, ds, ds.means())
    assert [r["setting"] for r in rows] == ["all", "only-tactile", "only-ft", "hide-tactile", "hide-ft"]
    for r in rows:
        assert r["tp"] + r["fp"] + r["tn"] + r["fn"] == len(ds), "confusion counts sum to the split size"
    sal = gradcam(model, {m: torch.from_numpy(ds.inputs[m][:1].copy()) for m in model.modalities},
                  {m: torch.ones(1, T) for m in model.modalities}, "tactile")
    assert sal.shape == (T, H, W) and (sal >= 0).all()
    out = pixel_fidelity(model, ds, "tactile", n=3, steps=5)
    assert 0.0 <= out["pfs"] <= 1.0 and len(out["curve_mean"]) == 6


def test_confusion_counts_sum_to_the_split_size():
    labels = np.array([1, 0, 1, 1, 0, 0, 0], np.float32)
    logits = np.array([2.0, 1.0, -1.0, 3.0, -2.0, 0.5, -0.1])
    s = scores(labels, logits)
    assert (s["tp"], s["fp"], s["tn"], s["fn"]) == (2, 2, 2, 1)
    assert s["tp"] + s["fp"] + s["tn"] + s["fn"] == len(labels) == s["pred_1"] + s["pred_0"]
    assert abs(s["precision"] - 0.5) < 1e-9 and abs(s["recall"] - 2 / 3) < 1e-9
