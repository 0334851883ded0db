"""Training a slip model with the seeds' recipe (R2 §2.3, R3 §2.2 and §3.1).

    python -m temu_models.train --dataset D --config run.json --out OUT [--resume] [--no-progress]

What one iteration does (iteration t, 0-based, of `train.iterations`):

1. lr = `step_lr(train.lr, t, train.step_at, train.gamma)` (SGD, momentum 0.9, weight decay 0.01 by default).
2. the batch `DeferredResampler.batch(t)` of the split's train part: uniform, class-rebalanced with strength
   `drs_sigma` from `drs_start` when `drs` (see `recipes.DeferredResampler` for the exact rule).
3. loss = BCEWithLogits(slip_logit, y; pos_weight = n_neg/n_pos of the train labels)
          + λ · Σ_u BCEWithLogits(probe_logit_u, y; same pos_weight)          (R2 §4.4, R3 eq. 4)
   with λ = `model.aux_weight(ogm=train.ogm)`. When λ = 0 the probes are still fitted, as detached linear
   probes: their BCE is back-propagated into the probe parameters only (`model.probes`), so ρ is measured
   without changing what the model learns (R3 §2.1).
4. backward; s^u and ρ^u of the batch's probe logits (R3 eq. 1–2) are logged every iteration; with `ogm`,
   each modality's gradients are scaled by k^u = 1 − tanh(α ρ^u) when ρ^u > 1 (R3 eq. 5), then the step.
5. every `log_every` iterations and at the end: loss/accuracy on the split's val part (the best state by
   val loss is kept) and an atomic checkpoint.

`two_stage` (R3 §3.1.1): iterations [0, step_at) pretrain everything without DRS; from step_at every
parameter but the slip head's is frozen (and the frozen part runs in eval mode), a fresh SGD over the head
fine-tunes it, with DRS from step_at when `drs` (`drs_start` is not used).

A model with `enable_feature_cache()` (frozen backbones) trains with it on; the returned model has it off.

`tau_norm` (R3 §3.1.2, Kang et al. 2020): the slip head's final Linear(D, 1) is replaced by a
`TwoLogitHead` (two class weight vectors, slip logit = logit_1 − logit_0) for training; the kept / exported
state has its weights τ-normalised post-hoc and collapsed back to a Linear(D, 1) (`recipes.TwoLogitHead`).

The checkpoint (`OUT/checkpoint.pt`, written to a temporary file and `os.replace`d):

| key | content |
|---|---|
| `model` | state dict of the best-by-val model, loadable into `models.model_for(cfg.model, dataset)` (τ-normalised and collapsed when `tau_norm`); the last state when there is no val part |
| `train_model`, `optimizer`, `stage`, `rng` | the training state at `iteration` (training-form model), for `--resume` |
| `iteration` | iterations done |
| `best_val`, `best_iteration` | best val loss (pos-weighted BCE) and where |
| `config` | `asdict(RunConfig)` |
| `spec`, `spec_id`, `dataset_hash` | `dataset.spec`, `dataset.info["spec_id"]`, `dataset.hash` |
| `history` | one dict per iteration (below) |
| `pos_weight`, `finished`, `format`, `version` | |

History record: `iter`, `stage`, `lr`, `drs` (batch re-sampled), `batch_pos` (positives' share of the
batch), `probes` ("aux": trained by the aux losses, "detached": fitted as detached probes, "none"), `loss`,
`slip_loss`, `aux_loss`, `s` {modality: confidence}, `rho` {modality: ρ}, `k` {modality: k} (only with OGM),
`logit_std` (spread of the batch's slip logits: ~0 is a constant predictor), `grad` {part: L2 norm of the
gradient before the step (and before OGM scales it) — each modality's branch, `fusion`, `head`; `gradient_norms`}; on validation iterations also `val_loss` (pos-weighted BCE, the selection criterion),
`val_bce` (unweighted BCE, as `metrics.scores`), `val_acc`, `val_rho`. A copy goes to `OUT/history.json`.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import random
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .config import ConfigError, RunConfig
from .data import Dataset, DatasetError
from .recipes import (
    DeferredResampler,
    TwoLogitHead,
    apply_ogm,
    discrepancy_ratio,
    final_linear,
    find_slip_head,
    head_parameters,
    modality_confidence,
    modality_parameters,
    ogm_coefficients,
    pos_weight,
    probe_parameters,
    set_lr,
    step_lr,
    tau_normalize,
)

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_FORMAT = "temu-checkpoint"
CHECKPOINT_VERSION = 1
# Fields a resumed run may change: how long it runs, and where.
RESUMABLE_CHANGES = {("train", "iterations"), ("train", "device")}


@dataclass
class TrainResult:
    model: nn.Module  # the best-by-val model (plain build_model form), on CPU, in eval mode
    history: list[dict]
    best_val: float  # best val loss (nan without a val part)
    checkpoint: Path
    iteration: int = 0
    best_iteration: int = -1  # where the best val loss was (-1 without a val part)


def save_checkpoint(obj: dict, path: Path) -> None:
    """torch.save to a temporary file in the same folder, fsync, then os.replace: a reader (or a crash)
    sees the old checkpoint or the new one, never a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _flat(d: dict, prefix=()) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and prefix == ():
            out.update(_flat(v, (k,)))
        else:
            out[prefix + (k,)] = v
    return out


def _check_resume(ck: dict, dataset: Dataset, cfg: RunConfig, path: Path) -> None:
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"--resume: {path} is not a TEMU training checkpoint")
    if ck.get("spec") != dataset.spec:
        raise ConfigError(
            f"--resume: {path} was trained on window spec {ck.get('spec_id') or '?'}, but {dataset.root} has spec "
            f"{dataset.info.get('spec_id') or '?'} (a different spec.json); resume with the checkpoint's dataset"
        )
    if ck.get("dataset_hash") and dataset.hash and ck["dataset_hash"] != dataset.hash:
        raise ConfigError(
            f"--resume: {path} was trained on dataset {ck['dataset_hash'][:12]}…, {dataset.root} is "
            f"{dataset.hash[:12]}… (same spec, other windows); a resumed run would not be the same run"
        )
    old, new = _flat(ck.get("config", {})), _flat(asdict(cfg))
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k) and k not in RESUMABLE_CHANGES)
    if diff:
        desc = ", ".join(f"{'.'.join(k)} {old.get(k)!r} → {new.get(k)!r}" for k in diff)
        raise ConfigError(f"--resume: the config differs from {path}'s: {desc} (only train.iterations and "
                          f"train.device may change)")
    if int(ck["iteration"]) > cfg.train.iterations:
        raise ConfigError(f"--resume: {path} is at iteration {ck['iteration']}, beyond train.iterations "
                          f"{cfg.train.iterations}")


def _aux_weight(model, cfg: RunConfig) -> float:
    """λ of the probe losses: `model.aux_weight(ogm=cfg.train.ogm)` (or `aux_weight()` when it takes no
    `ogm`), `cfg.model.aux_weight` for a model without the method."""
    fn = getattr(model, "aux_weight", None)
    if not callable(fn):
        return float(cfg.model.aux_weight)
    try:
        takes_ogm = "ogm" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        takes_ogm = False
    return float(fn(ogm=cfg.train.ogm) if takes_ogm else fn())


def _device(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError) as e:
        raise ConfigError(f"train.device: {name!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"train.device: {name!r} but CUDA is not available")
    return dev


def _tensors(ds: Dataset, names: list[str]):
    x = {n: torch.from_numpy(np.ascontiguousarray(ds.inputs[n], dtype=np.float32)) for n in names}
    m = {n: torch.from_numpy(np.ascontiguousarray(ds.masks[n], dtype=np.float32)) for n in names}
    y = torch.from_numpy(np.ascontiguousarray(ds.labels, dtype=np.float32))
    return x, m, y


def hide_modalities(xb: dict, mb: dict, means: dict, p: float, gen: torch.Generator,
                    weights: dict[str, float] | None = None, count: int = 1) -> torch.Tensor:
    """Modality dropout, in place: each window, with probability `p`, loses `count` modalities (drawn without
    replacement, uniformly or by the relative `weights` by name — one not listed is never drawn), each replaced
    by its dataset mean (`means[n]`: one timestep, broadcast over time) and marked present. Returns which
    modalities each window lost: bool [windows, modalities], in `xb`'s order."""
    names = list(xb)
    b = next(iter(xb.values())).shape[0]
    hidden = torch.zeros((b, len(names)), dtype=torch.bool)
    if p <= 0 or len(names) < 2:
        return hidden
    hit = torch.rand(b, generator=gen) < p
    if weights is None and count == 1:
        # The draws of the uniform one-modality dropout (the default model's): kept as they were.
        which = torch.randint(len(names), (b,), generator=gen)
        rows = hit.nonzero(as_tuple=True)[0]
        hidden[rows, which[rows]] = True
    else:
        w = torch.tensor([1.0 if weights is None else float(weights.get(n, 0.0)) for n in names], dtype=torch.float64)
        k = min(count, int((w > 0).sum()), len(names) - 1)
        pick = torch.multinomial(w.expand(b, -1), k, replacement=False, generator=gen)
        hidden.scatter_(1, pick, True)
        hidden[~hit] = False
    for j, n in enumerate(names):
        rows = hidden[:, j].nonzero(as_tuple=True)[0]
        if len(rows):
            rows = rows.to(xb[n].device)
            xb[n][rows] = means[n].to(xb[n].device)
            mb[n][rows] = 1.0
    return hidden


def _losses(slip, probes, y, pw, aux):
    slip_loss = F.binary_cross_entropy_with_logits(slip, y, pos_weight=pw)
    if probes is None or probes.numel() == 0:
        aux_loss = slip_loss.new_zeros(())
    else:
        aux_loss = sum(F.binary_cross_entropy_with_logits(probes[:, j], y, pos_weight=pw)
                       for j in range(probes.shape[1]))
    total = slip_loss + aux * aux_loss if aux != 0 else slip_loss
    return total, slip_loss, aux_loss


# Per-modality containers of the models (`models.py`): encoder, balanced projection, token projection, the
# bottleneck's per-modality transformer and [CLS].
BRANCH_PARTS = ("encoders", "proj", "tok", "modal", "cls")


def gradient_norms(model: nn.Module, names: list[str]) -> dict[str, float]:
    """L2 norm of the current gradients, per part of the model: each modality's branch (parameters under
    `<part>.<m>` for the parts in `BRANCH_PARTS`), `head` (the slip head), `fusion` (everything else: the
    LSTM/GRU, the shared transformer blocks and embeddings, the bottleneck tokens and their cross-attention). The
    probes are left out (they are fitted on their own).
    A part without gradients (frozen, or the second stage of two-stage training) is 0.0."""
    sq: dict[str, list[Tensor]] = {**{n: [] for n in names}, "fusion": [], "head": []}
    for pname, p in model.named_parameters():
        if p.grad is None or not p.requires_grad:  # frozen: a stale gradient from before the freeze is not this step's
            continue
        parts = pname.split(".")
        if parts[0] == "probes":
            continue
        if parts[0] in BRANCH_PARTS and len(parts) > 1 and parts[1] in sq:
            key = parts[1]
        elif parts[0] in ("head", "slip_head", "classifier"):
            key = "head"
        else:
            key = "fusion"
        sq[key].append(p.grad.detach().float().pow(2).sum())
    return {k: math.sqrt(float(torch.stack(v).sum())) if v else 0.0 for k, v in sq.items()}


@torch.no_grad()
def _validate(model, x, m, y, names, pw, device, chunk: int = 512) -> dict:
    was_training = model.training
    model.eval()
    slips, probes = [], []
    for s in range(0, len(y), chunk):
        xb = {n: x[n][s:s + chunk].to(device) for n in names}
        mb = {n: m[n][s:s + chunk].to(device) for n in names}
        o, p = model(xb, mb)
        slips.append(o.float().cpu())
        probes.append(p.float().cpu())
    model.train(was_training)
    slip = torch.cat(slips)
    probe = torch.cat(probes)
    rho = discrepancy_ratio(modality_confidence(probe, y))
    return {
        "val_loss": float(F.binary_cross_entropy_with_logits(slip, y, pos_weight=pw.cpu())),
        "val_bce": float(F.binary_cross_entropy_with_logits(slip, y)),
        "val_acc": float(((slip >= 0).float() == (y > 0.5).float()).float().mean()),
        "val_rho": {n: float(v) for n, v in zip(names, rho)},
    }


def train(
    dataset: Dataset,
    cfg: RunConfig,
    out_dir: str | Path,
    progress: bool = True,
    resume: bool = False,
    build_model: Callable | None = None,
) -> TrainResult:
    """Trains `cfg` on `dataset`'s `cfg.train.split` train part, selects on its val part, checkpoints to
    `out_dir/checkpoint.pt`. Every config/dataset/checkpoint problem is raised (ConfigError, DatasetError)
    before the first iteration. `build_model`: a `(cfg, shapes)` hook for tests and custom models; without it the
    model is `temu_models.models.model_for(cfg.model, dataset)`."""
    out_dir = Path(out_dir)
    ckpt_path = out_dir / CHECKPOINT
    t = cfg.train

    # ---- everything that can be refused, before any training
    t.validate(cfg.model.modalities)
    cfg.model.validate(dataset.names)
    if t.log_every < 1:
        raise ConfigError("train.log_every must be at least 1")
    if t.two_stage and not 0 < t.step_at < t.iterations:
        raise ConfigError(f"train.two_stage: the fine-tune stage starts at train.step_at ({t.step_at}), which must "
                          f"be in 1..train.iterations-1 ({t.iterations - 1})")
    if t.ogm and not t.ogm_alpha >= 0:
        raise ConfigError("train.ogm_alpha must be >= 0")
    if dataset.split_specs and dataset.normalized_for != t.split:
        raise ConfigError(
            f"{dataset.root}: its ft/proprio are standardised with the {dataset.normalized_for!r} split's training "
            f"statistics, but train.split is {t.split!r}: train on `dataset.for_split({t.split!r})` so that the "
            "normalisation (and the spec the model embeds) comes from this split's training windows only")
    if dataset.pre_decision_ns != t.pre_decision_ns:
        raise ConfigError(
            f"train.pre_decision_ms: the run asks for {t.pre_decision_ms:g} ms of pre-decision windows, the dataset "
            f"was loaded with {dataset.pre_decision_ns / 1e6:g} ms: load it with `data.load_for(D, cfg)`")
    device = _device(t.device)
    train_ds = dataset.split(t.split, "train")
    val_ds = dataset.split(t.split, "val")
    if len(train_ds) == 0:
        raise DatasetError(f"{dataset.root}: split {t.split!r} has no train rows")
    ck = None
    if resume:
        if not ckpt_path.is_file():
            raise ConfigError(f"--resume: {ckpt_path}: no checkpoint to resume")
        try:
            ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 — a damaged file is a refusal, not a crash
            raise ConfigError(f"--resume: {ckpt_path}: unreadable checkpoint ({e})") from None
        _check_resume(ck, dataset, cfg, ckpt_path)

    _seed_everything(t.seed)
    if build_model is None:
        from .models import model_for  # noqa: PLC0415 — models.py is optional at import time
        model = model_for(cfg.model, dataset)
    else:
        model = build_model(cfg.model, dataset.info["inputs"])
    names = list(model.modalities)
    missing = [n for n in names if n not in dataset.inputs]
    if missing:
        raise ConfigError(f"model.modalities: {', '.join(missing)} not in the dataset (it has {', '.join(dataset.names)})")
    aux = _aux_weight(model, cfg)
    if t.ogm:
        if aux <= 0:
            raise ConfigError("train.ogm: OGM scales the probes' gradients, which need the auxiliary losses "
                              "(R3 eq. 4): the model's aux_weight must be > 0")
        for n in names:
            if not modality_parameters(model, n):
                raise ConfigError(f"train.ogm: cannot find the parameters of modality {n!r} in "
                                  f"{type(model).__name__} (it needs modality_parameters(name) or branch_parameters(name))")
    tau_path, tau_bias = None, False
    if t.tau_norm:
        try:
            owner, key, tau_path = final_linear(model)
        except LookupError as e:
            raise ConfigError(f"train.tau_norm: {e}") from None
        lin = owner._modules[key]
        if not isinstance(lin, nn.Linear) or lin.out_features != 1:
            raise ConfigError(f"train.tau_norm: the slip head's final layer {tau_path} is not a Linear(D, 1)")
        tau_bias = lin.bias is not None
        owner._modules[key] = TwoLogitHead(lin.in_features)
    if t.two_stage:
        try:
            hp = head_parameters(model)
            head_module = getattr(*find_slip_head(model))
        except LookupError as e:
            raise ConfigError(f"train.two_stage: {e}") from None
        if not hp:
            raise ConfigError("train.two_stage: the slip head has no parameters to fine-tune")
    model.to(device)
    requires_grad = {id(p): p.requires_grad for p in model.parameters()}
    # aux == 0: the probes are fitted as detached linear probes (their loss reaches only their own parameters)
    detached_probes = probe_parameters(model) if aux == 0 else []
    caches = model.enable_feature_cache() if hasattr(model, "enable_feature_cache") else {}

    # ---- training state
    x_tr, m_tr, y_tr = _tensors(train_ds, names)
    # The same means the export records for degraded-mode imputation.
    hide_means = {n: torch.from_numpy(v) for n, v in dataset.means().items() if n in names}
    x_va, m_va, y_va = _tensors(val_ds, names)
    pw_value = pos_weight(train_ds.labels)
    pw = torch.tensor(pw_value, dtype=torch.float32, device=device)
    drs_start = (t.step_at if t.two_stage else t.drs_start) if t.drs else None
    sampler = DeferredResampler(train_ds.labels, drs_start, t.drs_sigma, t.seed, t.batch_size)

    def make_opt(params):
        return torch.optim.SGD(params, lr=t.lr, momentum=t.momentum, weight_decay=t.weight_decay)

    def export_state() -> dict:
        sd = {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}
        if tau_path is not None:
            w = sd.pop(f"{tau_path}.weight")
            wn = tau_normalize(w, t.tau)
            sd[f"{tau_path}.weight"] = (wn[1] - wn[0]).unsqueeze(0)
            if tau_bias:
                sd[f"{tau_path}.bias"] = torch.zeros(1, dtype=w.dtype)
        return sd

    stage = 1
    head_ids: set[int] = set()

    def enter_stage2():
        nonlocal stage, opt
        stage = 2
        head_ids.update(id(p) for p in hp)
        for p in model.parameters():
            p.requires_grad_(id(p) in head_ids)
        opt = make_opt([p for p in hp])

    opt = make_opt([p for p in model.parameters() if p.requires_grad])
    history: list[dict] = []
    best_val, best_iter, best_state = math.inf, -1, None
    start = 0
    if ck is not None:
        if int(ck.get("stage", 1)) == 2:
            enter_stage2()
        model.load_state_dict(ck["train_model"])
        opt.load_state_dict(ck["optimizer"])
        torch.set_rng_state(ck["rng"]["torch"])
        if ck["rng"].get("cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["rng"]["cuda"])
        history = list(ck["history"])
        start = int(ck["iteration"])
        best_val = float(ck["best_val"]) if ck.get("best_val") is not None else math.inf
        best_iter = int(ck.get("best_iteration", -1))
        best_state = ck["model"]

    def checkpoint(iteration: int) -> None:
        nonlocal best_state
        if len(val_ds) == 0:
            best_state = export_state()
        obj = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "model": best_state if best_state is not None else export_state(),
            "train_model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": opt.state_dict(),
            "stage": stage,
            "rng": {"torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
            "iteration": iteration,
            "best_val": best_val if math.isfinite(best_val) else None,
            "best_iteration": best_iter,
            "config": asdict(cfg),
            "spec": dataset.spec,
            "spec_id": dataset.info.get("spec_id", ""),
            "dataset_hash": dataset.hash,
            "history": history,
            "pos_weight": pw_value,
            "finished": iteration >= t.iterations,
        }
        save_checkpoint(obj, ckpt_path)
        _write_text_atomic(out_dir / "history.json", json.dumps(history))

    from tqdm import tqdm

    bar = tqdm(total=t.iterations, initial=start, disable=not progress, desc="train", dynamic_ncols=True)
    try:
        for it in range(start, t.iterations):
            if t.two_stage and stage == 1 and it >= t.step_at:
                enter_stage2()
            lr = step_lr(t.lr, it, t.step_at, t.gamma)
            set_lr(opt, lr)
            if stage == 2:
                model.eval()
                head_module.train()
            else:
                model.train()
            idx = torch.from_numpy(sampler.batch(it))
            xb = {n: x_tr[n][idx].to(device) for n in names}
            mb = {n: m_tr[n][idx].to(device) for n in names}
            yb = y_tr[idx].to(device)
            if t.modality_dropout > 0:
                gen = torch.Generator().manual_seed(t.seed * 1_000_003 + it)
                hide_modalities(xb, mb, hide_means, t.modality_dropout, gen, t.modality_dropout_weights,
                                t.modality_dropout_count)
            slip, probes = model(xb, mb)
            loss, slip_loss, aux_loss = _losses(slip, probes, yb, pw, aux)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"iteration {it}: the loss is {float(loss.detach())} (lr {lr}); the last good "
                                         f"state is in {ckpt_path}")
            opt.zero_grad(set_to_none=True)
            fit = [p for p in detached_probes if p.requires_grad]
            if fit:
                loss.backward(retain_graph=True)
                aux_loss.backward(inputs=fit)
            else:
                loss.backward()
            s = modality_confidence(probes, yb).cpu()
            rho = discrepancy_ratio(s)
            rec = {
                "iter": it, "stage": stage, "lr": lr, "drs": sampler.resampling(it),
                "batch_pos": float((yb > 0.5).float().mean()),
                "probes": "aux" if aux > 0 else "detached" if fit else "none",
                "loss": float(loss.detach()), "slip_loss": float(slip_loss.detach()),
                "aux_loss": float(aux_loss.detach()),
                "s": {n: float(v) for n, v in zip(names, s)},
                "rho": {n: float(v) for n, v in zip(names, rho)},
                "logit_std": float(slip.detach().std()) if slip.numel() > 1 else 0.0,
                "grad": gradient_norms(model, names),
            }
            if t.ogm:
                k = ogm_coefficients(rho, t.ogm_alpha)
                apply_ogm(model, k, names)
                rec["k"] = {n: float(v) for n, v in zip(names, k)}
            opt.step()
            done = it + 1
            if done % t.log_every == 0 or done == t.iterations:
                if len(val_ds):
                    v = _validate(model, x_va, m_va, y_va, names, pw, device)
                    rec.update(v)
                    if v["val_loss"] < best_val:
                        best_val, best_iter, best_state = v["val_loss"], done, export_state()
                history.append(rec)
                checkpoint(done)
            else:
                history.append(rec)
            bar.update(1)
            bar.set_postfix(loss=f"{rec['loss']:.4f}", **({"val": f"{rec['val_loss']:.4f}"} if "val_loss" in rec else {}))
    finally:
        bar.close()

    if best_state is None:  # no val part
        best_state = export_state()
    # The returned model: plain head, best state, CPU, eval mode, the build's requires_grad flags, no
    # training-time feature cache.
    for e in getattr(model, "encoders", {}).values() if caches else ():
        if getattr(e, "cache", None) is not None:
            e.cache = None
    if tau_path is not None:
        owner, key, _ = final_linear(model)
        owner._modules[key] = nn.Linear(owner._modules[key].in_features, 1, bias=tau_bias)
    for p in model.parameters():
        p.requires_grad_(requires_grad.get(id(p), True))
    model.load_state_dict(best_state)
    model = model.cpu().eval()
    return TrainResult(model=model, history=history, best_val=best_val if math.isfinite(best_val) else float("nan"),
                       checkpoint=ckpt_path, iteration=max(start, t.iterations), best_iteration=best_iter)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m temu_models.train", description="train a TEMU slip model")
    ap.add_argument("--dataset", required=True, help="a `temu dataset build` folder")
    ap.add_argument("--config", required=True, help="run config JSON ({\"model\": {...}, \"train\": {...}})")
    ap.add_argument("--out", required=True, help="run folder (checkpoint.pt, history.json)")
    ap.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    from . import data as data_mod

    try:
        cfg = RunConfig.load(a.config)
        ds = data_mod.load_for(a.dataset, cfg).for_split(cfg.train.split)
        res = train(ds, cfg, Path(a.out), progress=not a.no_progress, resume=a.resume)
    except (ConfigError, DatasetError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"trained {res.iteration} iterations: best val loss {res.best_val:.4f}; checkpoint {res.checkpoint}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
