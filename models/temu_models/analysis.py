"""The seeds' intrinsic metrics (R3 §2.1) for a trained model on a split.

- Modality confidence s^u and discrepancy ratio ρ^u (eq. 1–2) from the
  per-modality probe logits.
- Hide-all-but-one and hide-one ablations by dataset-mean imputation (R3
  Tables 3–4): a hidden modality's input is replaced, at every timestep, by the
  dataset-wide mean of one timestep (masks set to 1, as if the mean had been
  observed), so the model sees "no information" rather than a missing stream.
- Pixel Fidelity Score (eq. 3): GradCAM saliency on an image encoder's last
  convolution, then the insertion protocol (Petsiuk et al. 2018): start from a
  Gaussian-blurred image, restore pixels in descending saliency, record the
  model's confidence in its original prediction after each k % and take the
  area under that curve over k ∈ [0, 100] % (trapezoid, x scaled to [0, 1]).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .data import Dataset
from .metrics import predict, scores
from .recipes import discrepancy_ratio, modality_confidence


def confidence_and_rho(model, ds: Dataset) -> dict[str, dict[str, float]]:
    """{modality: {"s": s^u, "rho": ρ^u}} over the whole split."""
    _, probes = predict(model, ds)
    s = modality_confidence(torch.from_numpy(probes), torch.from_numpy(ds.labels))
    rho = discrepancy_ratio(s)
    return {m: {"s": float(s[i]), "rho": float(rho[i])} for i, m in enumerate(model.modalities)}


def impute(ds: Dataset, hidden: list[str], means: dict[str, np.ndarray]) -> Dataset:
    """A copy of `ds` whose `hidden` modalities are replaced by their dataset mean."""
    out = ds.select(np.arange(len(ds)))
    for m in hidden:
        x = out.inputs[m]
        out.inputs[m] = np.broadcast_to(means[m][None, None], x.shape).astype(np.float32).copy()
        out.masks[m] = np.ones_like(out.masks[m])
    return out


def ablations(model, ds: Dataset, means: dict[str, np.ndarray]) -> list[dict]:
    """Rows `all`, `only-<m>` (hide all but m) and `hide-<m>` with the seeds' metrics."""
    mods = list(model.modalities)
    rows = [{"setting": "all", **scores(ds.labels, predict(model, ds)[0])}]
    if len(mods) > 1:
        for m in mods:
            only = impute(ds, [o for o in mods if o != m], means)
            rows.append({"setting": f"only-{m}", **scores(ds.labels, predict(model, only)[0])})
        for m in mods:
            hid = impute(ds, [m], means)
            rows.append({"setting": f"hide-{m}", **scores(ds.labels, predict(model, hid)[0])})
    return rows


def _last_conv(module: nn.Module) -> nn.Conv2d:
    convs = [m for m in module.modules() if isinstance(m, nn.Conv2d)]
    if not convs:
        raise ValueError("the image encoder has no convolution to take GradCAM from")
    return convs[-1]


def gradcam(model, window: dict[str, torch.Tensor], masks: dict[str, torch.Tensor], modality: str) -> np.ndarray:
    """GradCAM saliency `[T, H, W]` of one window's image input `modality` for
    the model's predicted class (slip logit sign)."""
    conv = _last_conv(model.encoders[modality])
    acts, grads = [], []
    h1 = conv.register_forward_hook(lambda _m, _i, o: acts.append(o))
    h2 = conv.register_full_backward_hook(lambda _m, _gi, go: grads.append(go[0]))
    try:
        model.eval()
        model.zero_grad(set_to_none=True)
        logit, _ = model(window, masks)
        score = logit[0] if float(logit[0].detach()) >= 0 else -logit[0]
        score.backward()
    finally:
        h1.remove()
        h2.remove()
    a, g = acts[-1].detach(), grads[-1].detach()  # [T, C, h, w] (batch 1 folded with T)
    w = g.mean(dim=(2, 3), keepdim=True)
    cam = F.relu((w * a).sum(dim=1, keepdim=True))
    H, W = window[modality].shape[-2:]
    cam = F.interpolate(cam, size=(H, W), mode="bilinear", align_corners=False)[:, 0]
    return cam.numpy()


def _blur(x: torch.Tensor, sigma: float = 2.0) -> torch.Tensor:
    """Separable Gaussian blur over the last two axes of `[..., H, W]`."""
    r = max(1, int(3 * sigma))
    k = torch.exp(-(torch.arange(-r, r + 1, dtype=torch.float32) ** 2) / (2 * sigma**2))
    k = (k / k.sum()).to(x.dtype)
    shape = x.shape
    y = x.reshape(-1, 1, *shape[-2:])
    y = F.conv2d(F.pad(y, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    y = F.conv2d(F.pad(y, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return y.reshape(shape)


@torch.no_grad()
def insertion_curve(model, window: dict[str, torch.Tensor], masks: dict[str, torch.Tensor], modality: str,
                    saliency: np.ndarray, steps: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """(k in [0, 1], confidence c_ins(k)) for `steps + 1` points. `saliency` is
    `[T, H, W]`; the pixel ordering is over (t, y, x), all channels of a pixel
    restored together."""
    model.eval()
    logit, _ = model(window, masks)
    positive = float(logit[0]) >= 0
    x = window[modality]  # [1, T, C, H, W]
    blurred = _blur(x)
    T, H, W = saliency.shape
    order = np.argsort(-saliency.reshape(-1), kind="stable")
    ks = np.linspace(0.0, 1.0, steps + 1)
    conf = []
    for k in ks:
        keep = np.zeros(T * H * W, dtype=bool)
        keep[order[: int(round(k * T * H * W))]] = True
        m = torch.from_numpy(keep.reshape(1, T, 1, H, W))
        w = dict(window)
        w[modality] = torch.where(m, x, blurred)
        p = torch.sigmoid(model(w, masks)[0][0])
        conf.append(float(p if positive else 1 - p))
    return ks, np.asarray(conf)


def pfs(ks: np.ndarray, conf: np.ndarray) -> float:
    """R3 eq. 3: area under the insertion curve."""
    return float(np.trapezoid(conf, ks))


def pixel_fidelity(model, ds: Dataset, modality: str, n: int = 16, steps: int = 20, seed: int = 0) -> dict:
    """Mean PFS over `n` windows of the split with GradCAM saliency, beside the
    PFS of a random pixel ordering (the chance reference)."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(ds), size=min(n, len(ds)), replace=False)
    got, chance, curves = [], [], []
    for i in idx:
        window = {m: torch.from_numpy(ds.inputs[m][i : i + 1].copy()) for m in model.modalities}
        masks = {m: torch.from_numpy(ds.masks[m][i : i + 1].copy()) for m in model.modalities}
        sal = gradcam(model, window, masks, modality)
        ks, c = insertion_curve(model, window, masks, modality, sal, steps)
        got.append(pfs(ks, c))
        curves.append(c)
        ks_r, c_r = insertion_curve(model, window, masks, modality, rng.random(sal.shape), steps)
        chance.append(pfs(ks_r, c_r))
    return {"modality": modality, "pfs": float(np.mean(got)), "pfs_random": float(np.mean(chance)), "n": len(idx),
            "curve_k": ks.tolist(), "curve_mean": np.mean(curves, axis=0).tolist()}
