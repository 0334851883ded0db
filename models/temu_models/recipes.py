"""The seeds' training recipes as small, pure pieces (`train.py` puts them together).

- `pos_weight`: BCEWithLogits' pos_weight from the training labels (R2 §2.3).
- `DeferredResampler`: deferred re-sampling (DRS, R2 §2.3 / R3 §3.1.1): uniform batches, then
  class-rebalanced batches from `start_iter` with strength σ.
- `modality_confidence`, `discrepancy_ratio`, `ogm_coefficients`, `apply_ogm`: R3 §2.1 eq. 1–2 and
  §2.2 modification 4 eq. 5 (on-the-fly gradient modulation, Peng et al. 2022).
- `TwoLogitHead`, `tau_normalize`, `two_logits_to_slip`: τ-normalisation (R3 §3.1.2, Kang et al. 2020).
- `step_lr`: the step-decay schedule (R2 §2.3: ×0.1 at iteration 300).
- `find_slip_head`, `head_parameters`, `modality_parameters`: how the recipes find a model's parts.

Model parts the recipes need (the `SlipModel` contract, beyond `forward`/`modalities`/`aux_weight`):

- `modality_parameters(name)` (or `branch_parameters(name)`) `-> Iterable[Parameter]`: the parameters
  of modality `name`'s encoder and probe (everything OGM's k^u should scale). Fallback when the model
  has neither: every parameter whose
  dotted name has a component equal to `name`, starting with `name_` or ending with `_name`
  (`encoders.ft.0.weight`, `probes.ft.weight`, `ft_encoder.weight`, `probe_ft.bias`).
- the slip head: a submodule attribute `head` (or `slip_head`, `classifier`) that maps the fused
  embedding to the slip logit, either an `nn.Linear(D, 1)` or an `nn.Sequential` ending in one; the
  model's forward must return `head(x).squeeze(-1)` (or equivalent). Two-stage fine-tuning trains
  only the head; τ-normalisation swaps its final `Linear(D, 1)` for a `TwoLogitHead(D)`.
- the probes: `probe_parameters()`, or a `probes` submodule. When the loss gives the probes no weight
  (`aux_weight() == 0`), the trainer still fits them as detached linear probes (their BCE is
  back-propagated into the probe parameters only), so ρ is measured without changing the training
  (R3 §2.1: "without requiring any modification to the training procedure").
- `aux_weight(ogm: bool = False)`: λ; the trainer passes `ogm=` when the method accepts it.
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

# ----------------------------------------------------------------------------- class imbalance


def pos_weight(labels) -> float:
    """n_negative / n_positive of the training labels (labels > 0.5 are positive, i.e. slip). 1.0 when
    either class is absent (nothing to rebalance; avoids 0 and ∞)."""
    y = np.asarray(labels, dtype=np.float64).ravel() > 0.5
    pos = int(y.sum())
    neg = int(y.size - pos)
    if pos == 0 or neg == 0:
        return 1.0
    return neg / pos


class DeferredResampler:
    """Batches of row indices for iteration t, a pure function of (labels, seed, t), so a resumed run
    draws exactly the batches an uninterrupted one would.

    Exact rule (c(i) ∈ {0, 1} is row i's class, n_c the class counts, N = Σ n_c, B = `batch_size`):

    - t < start_iter (or `start_iter` None: DRS off): uniform, epoch-wise without replacement. The
      index stream is π_0 ‖ π_1 ‖ …, π_e a permutation of 0..N-1 drawn with
      `np.random.default_rng([seed, 0, e])`; batch t is stream[t·B : (t+1)·B]. Each class appears in
      proportion n_c / N.
    - t ≥ start_iter: B rows i.i.d. with replacement (`np.random.default_rng([seed, 1, t])`) with
          P(i) = n_{c(i)}^(−σ) / Σ_j n_{c(j)}^(−σ),
      so class c's expected share of a batch is q_c = n_c^(1−σ) / Σ_c' n_c'^(1−σ):
      σ = 0 uniform (q_c = n_c / N), σ = 1 fully class-balanced (q_c = 1/2), σ = ½ square-root sampling
      (q_c ∝ √n_c; 80/20 labels give 1/3 positives). This is Kang et al.'s (2020) p_j ∝ n_j^q with
      q = 1 − σ.
    """

    def __init__(self, labels, start_iter: int | None, sigma: float, seed: int, batch_size: int = 200):
        if not 0.0 <= sigma <= 1.0:
            raise ValueError(f"DRS sigma must be in [0, 1], got {sigma}")
        if batch_size < 1:
            raise ValueError("batch_size must be at least 1")
        self.labels = (np.asarray(labels, dtype=np.float64).ravel() > 0.5).astype(np.int64)
        if self.labels.size == 0:
            raise ValueError("DeferredResampler needs at least one row")
        self.start_iter = start_iter
        self.sigma = float(sigma)
        self.seed = int(seed)
        self.batch_size = int(batch_size)
        self.counts = np.bincount(self.labels, minlength=2)
        w = np.where(self.counts[self.labels] > 0, self.counts[self.labels].astype(np.float64) ** (-self.sigma), 0.0)
        self.p = w / w.sum()
        self._perm_cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self.labels.size

    def resampling(self, iteration: int) -> bool:
        """Whether batch `iteration` is class-rebalanced (DRS active)."""
        return self.start_iter is not None and iteration >= self.start_iter

    def class_share(self, resampled: bool = True) -> np.ndarray:
        """Expected share of each class (0, 1) in a batch, with or without re-sampling."""
        n = self.counts.astype(np.float64)
        if not resampled:
            return n / n.sum()
        q = np.where(n > 0, n ** (1.0 - self.sigma), 0.0)
        return q / q.sum()

    def _perm(self, epoch: int) -> np.ndarray:
        p = self._perm_cache.get(epoch)
        if p is None:
            if len(self._perm_cache) > 4:
                self._perm_cache.clear()
            p = np.random.default_rng([self.seed, 0, epoch]).permutation(self.labels.size)
            self._perm_cache[epoch] = p
        return p

    def batch(self, iteration: int) -> np.ndarray:
        """Indices (int64 [B]) of batch `iteration`."""
        if iteration < 0:
            raise ValueError("iteration must be >= 0")
        B, N = self.batch_size, self.labels.size
        if self.resampling(iteration):
            rng = np.random.default_rng([self.seed, 1, iteration])
            return rng.choice(N, size=B, replace=True, p=self.p).astype(np.int64)
        start = iteration * B
        out = np.empty(B, np.int64)
        filled = 0
        while filled < B:
            epoch, offset = divmod(start + filled, N)
            take = min(B - filled, N - offset)
            out[filled:filled + take] = self._perm(epoch)[offset:offset + take]
            filled += take
        return out


# ----------------------------------------------------------------------------- modality balance (R3)


def modality_confidence(probe_logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """s [M]: R3 eq. 1 averaged over the batch. Per row, s_i^u = σ(ŷ_i^u) if y_i = 1 else 1 − σ(ŷ_i^u)
    (the probe's probability of the true class); returns (1/|B|) Σ_i s_i^u. R3 eq. 2 uses the batch
    sums Σ_i s_i^u; every modality sees the same batch, so the ratio ρ is the same with means.
    No gradient flows (it is a diagnostic / OGM control signal)."""
    with torch.no_grad():
        logits = torch.as_tensor(probe_logits).detach().float()
        if logits.dim() == 1:
            logits = logits[:, None]
        y = torch.as_tensor(labels, device=logits.device).detach().float().reshape(-1, 1) > 0.5
        p = torch.sigmoid(logits)
        s = torch.where(y, p, 1.0 - p)
        return s.mean(dim=0)


def discrepancy_ratio(s: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """ρ [M]: R3 eq. 2, ρ^u = s^u / ((1/(|M|−1)) Σ_{v≠u} s^v), s^u the batch confidence of
    `modality_confidence`. ρ^u > 1: u dominates; < 1: u is under-optimised. One modality: ρ = 1."""
    s = torch.as_tensor(s).detach().float()
    M = s.numel()
    if M < 2:
        return torch.ones_like(s)
    others = (s.sum() - s) / (M - 1)
    return s / others.clamp_min(eps)


def ogm_coefficients(rho: torch.Tensor, alpha: float) -> torch.Tensor:
    """k [M]: R3 eq. 5, k^u = 1 − tanh(α·ρ^u) when ρ^u > 1, else 1."""
    rho = torch.as_tensor(rho).detach().float()
    return torch.where(rho > 1.0, 1.0 - torch.tanh(alpha * rho), torch.ones_like(rho))


def _name_matches(param_name: str, modality: str) -> bool:
    for c in param_name.split("."):
        if c == modality or c.startswith(modality + "_") or c.endswith("_" + modality):
            return True
    return False


def _unique(params) -> list[nn.Parameter]:
    seen, out = set(), []
    for p in params:
        if id(p) not in seen:
            seen.add(id(p))
            out.append(p)
    return out


def modality_parameters(model: nn.Module, name: str) -> list[nn.Parameter]:
    """The parameters of modality `name` (encoder and probe): `model.modality_parameters(name)` or
    `model.branch_parameters(name)` when the model has one, else the name-matching fallback described
    in the module docstring."""
    fn = getattr(model, "modality_parameters", None) or getattr(model, "branch_parameters", None)
    if callable(fn):
        params = list(fn(name))
    else:
        params = [p for n, p in model.named_parameters() if _name_matches(n, name)]
    return _unique(params)


def probe_parameters(model: nn.Module) -> list[nn.Parameter]:
    """The probes' parameters: `model.probe_parameters()` when the model has it, else those of a
    `model.probes` module (e.g. a ModuleDict name → Linear(D, 1)); [] when neither exists."""
    fn = getattr(model, "probe_parameters", None)
    if callable(fn):
        return _unique(fn())
    probes = getattr(model, "probes", None)
    return _unique(probes.parameters()) if isinstance(probes, nn.Module) else []


def apply_ogm(model: nn.Module, k, modalities: Sequence[str] | None = None) -> None:
    """Scales, in place, the gradients of each modality's parameters by its k^u (call after
    `loss.backward()`, before `optimizer.step()`, R3 §2.2 mod. 4). `modalities` defaults to
    `model.modalities` (the column order of the probe logits). A parameter shared by several
    modalities is scaled once, by the first. Parameters without a gradient are skipped."""
    names = list(modalities if modalities is not None else model.modalities)
    k = [float(v) for v in torch.as_tensor(k).detach().float().cpu().reshape(-1)]
    if len(k) != len(names):
        raise ValueError(f"apply_ogm: {len(k)} coefficients for {len(names)} modalities")
    done: set[int] = set()
    for name, km in zip(names, k):
        for p in modality_parameters(model, name):
            if id(p) in done:
                continue
            done.add(id(p))
            if p.grad is not None and km != 1.0:
                p.grad.mul_(km)


# ----------------------------------------------------------------------------- τ-normalisation


def tau_normalize(weight: torch.Tensor, tau: float, eps: float = 1e-12) -> torch.Tensor:
    """w_c / ||w_c||^τ for each class row c of `weight` [C, D] (Kang et al. 2020). τ = 0: unchanged;
    τ = 1: unit-norm rows."""
    norms = weight.norm(dim=1, keepdim=True).clamp_min(eps)
    return weight / norms.pow(tau)


def two_logits_to_slip(logits: torch.Tensor) -> torch.Tensor:
    """The slip logit of two class logits [..., 2] (class 0 = pass, 1 = slip): logit_1 − logit_0.
    σ(logit_1 − logit_0) = softmax(logits)[1], so BCEWithLogits on it is the two-logit
    (log-)softmax cross-entropy, and pos_weight is the class weight of class 1."""
    return logits[..., 1] - logits[..., 0]


class TwoLogitHead(nn.Module):
    """Drop-in for a slip head's final `nn.Linear(D, 1)`: two class weight vectors W [2, D] (no bias,
    as Kang et al.'s τ-normalised classifier), forward returns (logit_1 − logit_0)[..., None], so the
    model still outputs one slip logit and trains with the same BCEWithLogits(pos_weight) loss —
    which is exactly the two-logit softmax cross-entropy of R3 §3.1.2.

    How τ-normalisation is applied (post-hoc, Kang et al. 2020): train the model with this head
    (joint training, all weights), then replace W by `tau_normalize(W, τ)` and never retrain.
    `to_linear(tau)` collapses the normalised head back to an `nn.Linear(D, 1)` with weight
    w̃_1 − w̃_0 (bias 0), so the exported model has the ordinary one-slip-logit head."""

    def __init__(self, in_features: int):
        super().__init__()
        self.in_features = in_features
        self.weight = nn.Parameter(torch.empty(2, in_features))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))  # nn.Linear's default

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return two_logits_to_slip(self.logits(x)).unsqueeze(-1)

    def slip_weight(self, tau: float | None = None) -> torch.Tensor:
        """[1, D]: the one-logit weight w̃_1 − w̃_0 (τ-normalised when `tau` is given)."""
        w = self.weight.detach()
        if tau is not None:
            w = tau_normalize(w, tau)
        return (w[1] - w[0]).unsqueeze(0)

    def to_linear(self, tau: float | None = None, bias: bool = True) -> nn.Linear:
        lin = nn.Linear(self.in_features, 1, bias=bias)
        with torch.no_grad():
            lin.weight.copy_(self.slip_weight(tau))
            if bias:
                lin.bias.zero_()
        return lin.to(self.weight.device)


# ----------------------------------------------------------------------------- heads, schedule

HEAD_ATTRS = ("head", "slip_head", "classifier")


def find_slip_head(model: nn.Module) -> tuple[nn.Module, str]:
    """(owner, attribute) of the model's slip head module (see the module docstring). Raises
    LookupError when the model has none."""
    for attr in HEAD_ATTRS:
        m = getattr(model, attr, None)
        if isinstance(m, nn.Module):
            return model, attr
    raise LookupError(f"{type(model).__name__} has no slip head attribute ({', '.join(HEAD_ATTRS)})")


def final_linear(model: nn.Module) -> tuple[nn.Module, str, str]:
    """(owner, key, dotted path) of the slip head's final `Linear(D, 1)` (or `TwoLogitHead`): the head
    itself, or the last module of a `Sequential` head. Raises LookupError otherwise."""
    owner, attr = find_slip_head(model)
    head = getattr(owner, attr)
    if isinstance(head, (nn.Linear, TwoLogitHead)):
        return owner, attr, attr
    if isinstance(head, nn.Sequential) and len(head) and isinstance(head[-1], (nn.Linear, TwoLogitHead)):
        key = str(len(head) - 1)
        return head, key, f"{attr}.{key}"
    raise LookupError(f"{type(model).__name__}.{attr} is neither a Linear(D, 1) nor a Sequential ending in one")


def head_parameters(model: nn.Module) -> list[nn.Parameter]:
    """The slip head's parameters (what two-stage fine-tuning trains): `model.head_parameters()` when
    the model has it, else the parameters of `find_slip_head`'s module."""
    fn = getattr(model, "head_parameters", None)
    if callable(fn):
        return list(fn())
    owner, attr = find_slip_head(model)
    return list(getattr(owner, attr).parameters())


def step_lr(base_lr: float, iteration: int, step_at: int | Sequence[int], gamma: float) -> float:
    """Step decay: base_lr · γ^(number of milestones ≤ iteration). R2 §2.3: 0.01, ×0.1 at 300."""
    milestones: Iterable[int] = (step_at,) if isinstance(step_at, int) else step_at
    return base_lr * gamma ** sum(1 for m in milestones if iteration >= m)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for g in optimizer.param_groups:
        g["lr"] = lr
