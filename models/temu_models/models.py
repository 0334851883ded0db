"""The seeds' slip models behind one contract (`build_model` → `SlipModel`).

    model = build_model(cfg, dataset.info["inputs"])
    slip_logit, probe_logits = model(inputs, masks)   # [B], [B, M]

`inputs[name]` is float32 `[B, *shape]` (README "Tensor layout": image `[B, T, 3·F1, H, W]`, ft `[B, T, F2, 6]`,
proprio `[B, T, 15]`), `masks[name]` float32 `[B, T]` (1 = the timestep has data). `model.modalities` lists the
model's inputs in `INPUT_ORDER` order. Probe `m` (column m of `probe_logits`) is a linear head on modality m's own
summary embedding: the per-modality [CLS] aux heads of the bottleneck transformer (R2 §4.4), and for the other
kinds a linear probe on the masked-mean-pooled features that modality feeds into fusion (R3 §2.1, modality
confidence / OGM). Probes are not detached: the loss decides whether they train (`aux_weight`).

Kinds (`ModelConfig.kind`):
- `pool_mlp` (R2 §2.1): encoder per timestep → masked mean over timesteps → MLP (→ mlp_hidden, ReLU, Dropout → 1).
- `rnn_fusion` (R2 §2.2–2.3, R3 modification 1): per-modality encoders → optional balanced projection
  (`cfg.projections[m]` wide) → per timestep, each modality's features are zeroed where it is masked and its mask
  is appended as one extra feature → concatenated → LSTM/GRU → first and last outputs concatenated → MLP.
- `transformer` (R2 §4.2.1): one token per modality per timestep (encoder → Linear to d_model) + learned temporal
  and modality embeddings, a [CLS] token appended last, `layers` encoder blocks, a linear head on [CLS].
- `bottleneck` (R2 §4.2.2): one transformer per modality (`layers`) with its own [CLS]; `bottleneck_tokens`
  learned tokens cross-attend (queries) to all modalities' tokens ([CLS] included; keys/values), repeated
  `bottleneck_layers` times (cross-attention + feed-forward, each residual + LayerNorm); mean of the bottleneck
  tokens → linear head; per-modality [CLS] → linear aux heads (= the probes).

Masked timesteps never attend or get attended to (key-padding masks); [CLS] and bottleneck tokens are never
masked, so a fully masked modality (dead sensor) still gives finite outputs.

Encoders (`encoders.py`): images → `ImageCNN` (`cfg.encoder == "cnn"`) or a frozen `FrameEncoder(FrozenBackbone)`;
`ft` → `SeriesCNN` (transformers) or `FtFeaturizer` (rnn_fusion, pool_mlp: the seeds' LSTM baselines flatten the
readings); `proprio` → `ProprioMLP` (transformers) or `FtFeaturizer` (rnn_fusion, pool_mlp: R2 §2.1.4 "exact same
model"). Transformer blocks and heads use `cfg.dropout`. `cfg.motion` (images) appends each timestep's
difference to the previous one, `cfg.tare` (ft, proprio) each reading's difference to the window's first present
timestep, `cfg.log_inputs` (ft, proprio) the raw readings (and tared differences) on a signed log scale (`signed_log`),
`cfg.lift` (ft) the window's F/T lift step (`lift_step`, newtons) on every reading, `cfg.margin` (proprio) each
timestep's grip margin against that step (`grip_margin`), as extra channels before the encoder.

Parts the recipes use (`recipes.py`): `model.head` (the slip head: a `Linear(D, 1)`, or a `Sequential` ending in
one; forward returns `head(z).squeeze(-1)`), `model.probes` (ModuleDict name → `Linear(D, 1)`),
`branch_parameters(name)` (what OGM scales), `aux_weight(ogm=False)`, `enable_feature_cache()`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from . import (CLOSED_N, GRIP_COMMAND, GRIP_FORCE, IMAGE_INPUTS, INPUT_ORDER, LIFT_S, MARGIN_FORCE_N, MARGIN_WEIGHT_N,
               lift_timesteps)
from .config import ConfigError, ModelConfig
from .encoders import FT_FEATURES, FeatureCache, FrameEncoder, FrozenBackbone, FtFeaturizer, ImageCNN, ProprioMLP, SeriesCNN


def _check_shapes(modalities: list[str], shapes: dict[str, list[int]]) -> dict[str, tuple[int, ...]]:
    out = {}
    for m in modalities:
        s = tuple(int(v) for v in shapes[m])
        rank = 4 if m in IMAGE_INPUTS else 3 if m == "ft" else 2
        if len(s) != rank or any(v < 1 for v in s):
            raise ConfigError(f"model.modalities: input {m!r} has shape {list(s)}, expected {rank} positive dims "
                              f"([T, 3*F1, H, W] / [T, F2, 6] / [T, 15])")
        if m in IMAGE_INPUTS and s[1] % 3 != 0:
            raise ConfigError(f"model.modalities: image input {m!r} has {s[1]} channels, not 3*F1")
        out[m] = s
    ts = {s[0] for s in out.values()}
    if len(ts) != 1:
        raise ConfigError(f"model.modalities: inputs disagree on the timestep count ({sorted(ts)})")
    return out


def make_encoder(cfg: ModelConfig, name: str, shape: tuple[int, ...], flat_series: bool) -> nn.Module:
    """The per-timestep encoder of input `name` (`shape` = `[T, ...]`); `flat_series` picks the LSTM baselines'
    `FtFeaturizer` for ft/proprio."""
    step = shape[1:]
    if name in (cfg.tare or []):
        step = (*step[:-1], step[-1] * 2)
    if name in (cfg.log_inputs or []):
        step = (*step[:-1], step[-1] * 2)
    if name == "ft" and cfg.lift:
        step = (*step[:-1], step[-1] + LIFT_CHANNELS)
    if name == "proprio" and cfg.margin:
        step = (*step[:-1], step[-1] + MARGIN_CHANNELS)
    if name in IMAGE_INPUTS:
        if cfg.encoder == "cnn":
            return ImageCNN(step[0] * (2 if name in (cfg.motion or []) else 1), cfg.embed_dim)
        return FrameEncoder(FrozenBackbone(cfg.encoder, cfg.encoder_weights), step[0] // 3)
    if flat_series:
        n = 1
        for v in step:
            n *= v
        return FtFeaturizer(n, FT_FEATURES)
    if name == "ft":
        return SeriesCNN(step[1], cfg.embed_dim)
    return ProprioMLP(step[0], cfg.embed_dim)


def tared(x: Tensor, mask: Tensor | None) -> Tensor:
    """`x [B, T, ..., C]` minus its first present timestep (mean over the axes between T and C), zero where masked.
    The first present timestep is picked by a cumulative sum of the mask, not a gather: the same graph in ONNX."""
    if mask is None:
        mask = torch.ones(x.shape[:2], dtype=x.dtype, device=x.device)
    first = mask * (torch.cumsum(mask, dim=1) == 1).to(x.dtype)  # one-hot [B, T] (all zero when nothing is present)
    ref = x.mean(dim=tuple(range(2, x.dim() - 1))) if x.dim() > 3 else x
    ref = (ref * first.unsqueeze(-1)).sum(dim=1)  # [B, C]
    ref = ref.reshape(ref.shape[0], *([1] * (x.dim() - 2)), ref.shape[-1])
    return (x - ref) * mask.reshape(*mask.shape, *([1] * (x.dim() - 2)))


LOG_SCALE = 0.1  # signed_log's unit, in standard deviations of the channel


def signed_log(u: Tensor) -> Tensor:
    """`sign(u)·log1p(|u| / LOG_SCALE)` for `u` in standard deviations: log|u| + const well above 0.1 std (a ratio
    of two readings is a difference), continuous and odd through 0 (noise about zero stays small)."""
    return torch.sign(u) * torch.log1p(torch.abs(u) / LOG_SCALE)


def _stats_of(field: str, name: str, normalization: dict, channels: int) -> tuple[Tensor, Tensor]:
    """The per-channel means and (positive) stds of input `name` in a spec's `normalization`; a ConfigError led by
    `field` when they are missing or malformed."""
    try:
        mean = torch.as_tensor(normalization[f"{name}_mean"], dtype=torch.float32)
        std = torch.as_tensor(normalization[f"{name}_std"], dtype=torch.float32)
    except KeyError as e:
        raise ConfigError(f"{field}: the dataset's normalisation has no {e.args[0]}") from None
    if mean.shape != (channels,) or std.shape != (channels,) or not bool((std > 0).all()):
        raise ConfigError(f"{field}: the normalisation of {name!r} has {list(mean.shape)} means / "
                          f"{list(std.shape)} stds, expected {channels} positive stds")
    return mean, std


def log_offsets(name: str, normalization: dict, channels: int) -> Tensor:
    """`mean / std` of input `name` from a spec's `normalization`: the standardised value plus it is the raw value
    in standard deviations, what `signed_log` takes."""
    mean, std = _stats_of("model.log_inputs", name, normalization, channels)
    return mean / std


LIFT_CHANNELS = 3  # `lift_step`'s: Fx, Fy, Fz
MARGIN_CHANNELS = 2  # `grip_margin`'s: of the measured grip force, of the command


def lift_delay(timestep_ns) -> int:
    """Timesteps from the gripper's closing to the lifted reading (`LIFT_S` at the spec's `timestep_ns`)."""
    steps = lift_timesteps(timestep_ns)
    if steps is None:
        raise ConfigError("model.lift: needs the dataset spec's timestep_ns (the lift is read "
                          f"{LIFT_S} s after the closing)")
    return steps


def lift_buffers(normalization: dict, ft_channels: int, proprio_channels: int, margin: bool = False) -> dict[str, Tensor]:
    """What `model.lift` reads newtons with, from a spec's `normalization`: the F/T force channels' means and stds
    (`lift_ft_mean`, `lift_ft_std`) and the grip force's mean and std (`lift_grip`); with `margin` (`model.margin`)
    the command's too (`lift_command`)."""
    ft_mean, ft_std = _stats_of("model.lift", "ft", normalization, ft_channels)
    p_mean, p_std = _stats_of("model.lift", "proprio", normalization, proprio_channels)
    out = {"lift_ft_mean": ft_mean[:LIFT_CHANNELS].clone(), "lift_ft_std": ft_std[:LIFT_CHANNELS].clone(),
           "lift_grip": torch.stack([p_mean[GRIP_FORCE], p_std[GRIP_FORCE]])}
    if margin:
        out["lift_command"] = torch.stack([p_mean[GRIP_COMMAND], p_std[GRIP_COMMAND]])
    return out


def lift_step(ft: Tensor, ft_mask: Tensor, grip_force: Tensor, proprio_mask: Tensor, delay: int) -> Tensor:
    """`[B, 3]`: the mean force of the F/T timestep `delay` after the gripper closes minus that of its closing
    (`ft [B, T, F2, ≥3]` and `grip_force [B, T]` raw, newtons) — `probe.lift_step` in the graph: the closing is the
    first timestep present in both with a grip force ≥ `CLOSED_N` (else the first present F/T timestep), the later
    one the last present F/T timestep up to `delay` after it; zero without any F/T. Indices by cumulative sums and
    comparisons, no gather: the same graph in ONNX."""
    f = ft[..., :LIFT_CHANNELS].mean(dim=2)  # [B, T, 3]
    T = f.shape[1]
    pos = torch.arange(T, dtype=f.dtype, device=f.device).unsqueeze(0)  # [1, T]
    closed = ft_mask * proprio_mask * (grip_force >= CLOSED_N).to(f.dtype)
    first_closed = closed * (torch.cumsum(closed, dim=1) == 1).to(f.dtype)
    first_present = ft_mask * (torch.cumsum(ft_mask, dim=1) == 1).to(f.dtype)
    closing = first_closed + (1.0 - first_closed.sum(dim=1, keepdim=True)) * first_present  # one-hot (or zero)
    at = (closing * pos).sum(dim=1, keepdim=True)
    # The last present F/T timestep in [closing, closing + delay] (the closing itself is one).
    span = ft_mask * (pos >= at).to(f.dtype) * (pos <= at + delay).to(f.dtype) * closing.sum(dim=1, keepdim=True)
    later = span * (torch.cumsum(span, dim=1) == span.sum(dim=1, keepdim=True)).to(f.dtype)
    return (later.unsqueeze(-1) * f).sum(dim=1) - (closing.unsqueeze(-1) * f).sum(dim=1)


def grip_margin(forces: Tensor, lift: Tensor) -> Tensor:
    """`forces [B, T, C]` (grip forces, newtons), `lift [B, 3]` (`lift_step`) → `[B, T, C]`: log(max(F,
    MARGIN_FORCE_N)) − log(max(lift Fz, 0) + MARGIN_WEIGHT_N) — what friction · grip force holds against the weight,
    up to log μ (`probe.grip_margin` in numpy)."""
    weight = torch.log(torch.clamp(lift[:, 2], min=0.0) + MARGIN_WEIGHT_N)
    return torch.log(torch.clamp(forces, min=MARGIN_FORCE_N)) - weight.reshape(-1, 1, 1)


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """`x [B, T, D]`, `mask [B, T]` → `[B, D]`: mean over unmasked timesteps (zeros when all are masked)."""
    return (x * mask.unsqueeze(-1)).sum(dim=1) / mask.sum(dim=1, keepdim=True).clamp(min=1.0)


class SlipModel(nn.Module):
    """Base of every model: per-modality encoders applied per timestep, and the shared helpers."""

    kind = ""

    def __init__(self, cfg: ModelConfig, shapes: dict[str, tuple[int, ...]], flat_series: bool = False,
                 normalization: dict | None = None, timestep_ns: int | None = None):
        super().__init__()
        self.cfg = cfg
        self.modalities: list[str] = [m for m in INPUT_ORDER if m in cfg.modalities]
        self.shapes = {m: shapes[m] for m in self.modalities}
        self.timesteps = self.shapes[self.modalities[0]][0]
        self.encoders = nn.ModuleDict({m: make_encoder(cfg, m, self.shapes[m], flat_series) for m in self.modalities})
        if cfg.log_inputs and normalization is None:
            raise ConfigError("model.log_inputs: needs the dataset's normalisation (a spec with `normalization`) to "
                              "recover the raw readings")
        for m in cfg.log_inputs or []:
            # A buffer, so a checkpoint and the exported graph carry the statistics the model was trained with.
            self.register_buffer(f"log_offset_{m}", log_offsets(m, normalization, self.shapes[m][-1]))
        if cfg.lift:
            if normalization is None:
                raise ConfigError("model.lift: needs the dataset's normalisation (a spec with `normalization`) to "
                                  "read the F/T and grip forces in newtons")
            self.lift_delay = lift_delay(timestep_ns)
            # Buffers: the checkpoint and the exported graph carry the statistics the model was trained with.
            for name, value in lift_buffers(normalization, self.shapes["ft"][-1], self.shapes["proprio"][-1],
                                            margin=cfg.margin).items():
                self.register_buffer(name, value)

    def lift_of(self, inputs: dict[str, Tensor], masks: dict[str, Tensor]) -> Tensor:
        """`[B, 3]`: `lift_step` of the window, from the standardised ft and proprio inputs (zero where masked)."""
        ft = inputs["ft"][..., :LIFT_CHANNELS] * self.lift_ft_std + self.lift_ft_mean
        grip = inputs["proprio"][..., GRIP_FORCE] * self.lift_grip[1] + self.lift_grip[0]
        return lift_step(ft, masks["ft"], grip, masks["proprio"], self.lift_delay)

    def margin_of(self, inputs: dict[str, Tensor], lift: Tensor) -> Tensor:
        """`[B, T, 2]`: `grip_margin` of each timestep's measured grip force and command against `lift`."""
        p = inputs["proprio"]
        forces = torch.stack([p[..., GRIP_FORCE] * self.lift_grip[1] + self.lift_grip[0],
                              p[..., GRIP_COMMAND] * self.lift_command[1] + self.lift_command[0]], dim=-1)
        return grip_margin(forces, lift)

    def extras(self, inputs: dict[str, Tensor], masks: dict[str, Tensor]) -> dict[str, Tensor]:
        """What `encode` appends beyond a modality's own input: `{"ft": lift}` with `cfg.lift`, and `{"proprio":
        margin}` with `cfg.margin`, else nothing."""
        if not self.cfg.lift:
            return {}
        lift = self.lift_of(inputs, masks)
        return {"ft": lift, "proprio": self.margin_of(inputs, lift)} if self.cfg.margin else {"ft": lift}

    def encode(self, m: str, x: Tensor, mask: Tensor | None = None, appended: Tensor | None = None) -> Tensor:
        """`[B, T, *step]` → `[B, T, D]` (T folded into the batch for the encoder). For an image input named in
        `cfg.motion`, each timestep's frames get their difference to the previous timestep's as extra channels
        (zero at the first timestep, and where either timestep is masked when `mask` [B, T] is given). For a series
        input named in `cfg.tare`, each reading gets its difference to the window's first present timestep (ft: the
        mean of that timestep's readings) as extra channels on the last axis (zero where masked). `appended` (what
        `extras` gives the modality: `[B, C]` for the window, `[B, T, C]` per timestep): appended to every reading of
        every timestep (zero where masked)."""
        step = self.shapes[m][1:]
        if m in (self.cfg.tare or []):
            x = torch.cat([x, tared(x, mask)], dim=-1)
            step = (*step[:-1], step[-1] * 2)
        if m in (self.cfg.log_inputs or []):
            # The raw value in stds (the tared difference is one already: the mean cancels); zero where masked.
            offset = getattr(self, f"log_offset_{m}")
            if m in (self.cfg.tare or []):
                offset = torch.cat([offset, torch.zeros_like(offset)])
            logs = signed_log(x + offset)
            if mask is not None:
                logs = logs * mask.reshape(*mask.shape, *([1] * (x.dim() - 2)))
            x = torch.cat([x, logs], dim=-1)
            step = (*step[:-1], step[-1] * 2)
        if appended is not None:
            a = appended
            shape = (a.shape[0], a.shape[1] if a.dim() == 3 else 1, *([1] * (x.dim() - 3)), a.shape[-1])
            extra = a.reshape(shape).expand(*x.shape[:-1], a.shape[-1])
            if mask is not None:
                extra = extra * mask.reshape(*mask.shape, *([1] * (x.dim() - 2)))
            x = torch.cat([x, extra], dim=-1)
            step = (*step[:-1], step[-1] + a.shape[-1])
        if m in (self.cfg.motion or []):
            prev = torch.cat([x[:, :1], x[:, :-1]], dim=1)
            diff = x - prev
            if mask is not None:
                both = mask * torch.cat([mask[:, :1], mask[:, :-1]], dim=1)
                diff = diff * both.reshape(*both.shape, *([1] * (x.dim() - 2)))
            x = torch.cat([x, diff], dim=2)
            step = (step[0] * 2, *step[1:])
        y = self.encoders[m](x.reshape(-1, *step))
        return y.reshape(-1, self.timesteps, y.shape[-1])

    def forward(self, inputs: dict[str, Tensor], masks: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def aux_weight(self, ogm: bool = False) -> float:
        """λ of the probe losses in the total loss: the bottleneck's aux losses always; the other kinds' probes only
        when the trainer runs OGM (R3 modification 4), with the same `cfg.aux_weight`."""
        return float(self.cfg.aux_weight) if ogm else 0.0

    def branch_parameters(self, m: str) -> list[nn.Parameter]:
        """Trainable parameters of modality m's own branch (encoder, projection, per-modality transformer, probe) —
        what OGM rescales."""
        mods = [self.encoders[m]]
        for attr in ("proj", "modal", "probes", "cls"):
            d = getattr(self, attr, None)
            if isinstance(d, (nn.ModuleDict, nn.ParameterDict)) and m in d:
                mods.append(d[m])
        ps: list[nn.Parameter] = []
        for x in mods:
            ps += list(x.parameters()) if isinstance(x, nn.Module) else [x]
        return [p for p in ps if p.requires_grad]

    def enable_feature_cache(self, max_items: int = 200_000) -> dict[str, FeatureCache]:
        """Caches frozen-backbone features per frame (training only; export is unaffected)."""
        return {m: e.enable_cache(max_items) for m, e in self.encoders.items() if isinstance(e, FrameEncoder)}


class PoolMLP(SlipModel):
    kind = "pool_mlp"

    def __init__(self, cfg, shapes, normalization=None, timestep_ns=None):
        super().__init__(cfg, shapes, flat_series=True, normalization=normalization, timestep_ns=timestep_ns)
        m = self.modalities[0]
        d = self.encoders[m].out_dim
        self.head = nn.Sequential(nn.Linear(d, cfg.mlp_hidden), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout), nn.Linear(cfg.mlp_hidden, 1))
        self.probes = nn.ModuleDict({m: nn.Linear(d, 1)})

    def forward(self, inputs, masks):
        m = self.modalities[0]
        z = masked_mean(self.encode(m, inputs[m], masks[m], self.extras(inputs, masks).get(m)), masks[m])
        return self.head(z).squeeze(-1), self.probes[m](z)


class RNNFusion(SlipModel):
    kind = "rnn_fusion"

    def __init__(self, cfg, shapes, normalization=None, timestep_ns=None):
        super().__init__(cfg, shapes, flat_series=True, normalization=normalization, timestep_ns=timestep_ns)
        proj = cfg.projections or {}
        for m, w in proj.items():
            if int(w) < 1:
                raise ConfigError(f"model.projections: {m!r} width must be at least 1")
        self.proj = nn.ModuleDict({m: nn.Linear(self.encoders[m].out_dim, int(proj[m])) for m in self.modalities if m in proj})
        widths = {m: int(proj[m]) if m in proj else self.encoders[m].out_dim for m in self.modalities}
        rnn = nn.LSTM if cfg.rnn == "lstm" else nn.GRU
        self.rnn = rnn(sum(widths.values()) + len(self.modalities), cfg.rnn_hidden, num_layers=cfg.rnn_layers,
                       batch_first=True, bidirectional=cfg.bidirectional, dropout=cfg.rnn_dropout if cfg.rnn_layers > 1 else 0.0)
        out = 2 * cfg.rnn_hidden * (2 if cfg.bidirectional else 1)
        self.head = nn.Sequential(nn.Linear(out, cfg.mlp_hidden), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout), nn.Linear(cfg.mlp_hidden, 1))
        self.probes = nn.ModuleDict({m: nn.Linear(widths[m], 1) for m in self.modalities})

    def forward(self, inputs, masks):
        feats, probes = [], []
        extra = self.extras(inputs, masks)
        for m in self.modalities:
            f = self.encode(m, inputs[m], masks[m], extra.get(m))
            if m in self.proj:
                f = self.proj[m](f)
            k = masks[m].unsqueeze(-1)
            probes.append(self.probes[m](masked_mean(f, masks[m])))
            feats += [f * k, k]
        out, _ = self.rnn(torch.cat(feats, dim=-1))
        z = torch.cat([out[:, 0], out[:, -1]], dim=-1)
        return self.head(z).squeeze(-1), torch.cat(probes, dim=-1)


def _encoder_layer(cfg: ModelConfig) -> nn.TransformerEncoderLayer:
    return nn.TransformerEncoderLayer(cfg.d_model, cfg.heads, cfg.ff_dim, dropout=cfg.dropout, batch_first=True)


def _encoder(cfg: ModelConfig, layers: int) -> nn.TransformerEncoder:
    return nn.TransformerEncoder(_encoder_layer(cfg), layers, enable_nested_tensor=False)


def _padding(mask: Tensor) -> Tensor:
    """`[B, T]` float mask (1 = data) → bool key-padding mask (True = ignore)."""
    return mask < 0.5


class _TokenModel(SlipModel):
    """Encoders + a Linear to d_model per modality, learned temporal embeddings."""

    def __init__(self, cfg, shapes, normalization=None, timestep_ns=None):
        super().__init__(cfg, shapes, flat_series=False, normalization=normalization, timestep_ns=timestep_ns)
        self.tok = nn.ModuleDict({m: nn.Linear(self.encoders[m].out_dim, cfg.d_model) for m in self.modalities})
        self.time = nn.Parameter(torch.randn(1, self.timesteps, cfg.d_model) * 0.02)

    def branch_parameters(self, m):
        return super().branch_parameters(m) + [p for p in self.tok[m].parameters() if p.requires_grad]

    def tokens(self, m: str, x: Tensor, mask: Tensor | None = None, appended: Tensor | None = None) -> Tensor:
        return self.tok[m](self.encode(m, x, mask, appended))


class Transformer(_TokenModel):
    kind = "transformer"

    def __init__(self, cfg, shapes, normalization=None, timestep_ns=None):
        super().__init__(cfg, shapes, normalization=normalization, timestep_ns=timestep_ns)
        M = len(self.modalities)
        self.modality = nn.Parameter(torch.randn(1, M, 1, cfg.d_model) * 0.02)
        self.cls_token = nn.Parameter(torch.randn(1, 1, cfg.d_model) * 0.02)
        self.encoder = _encoder(cfg, cfg.layers)
        self.head = nn.Linear(cfg.d_model, 1)
        self.probes = nn.ModuleDict({m: nn.Linear(cfg.d_model, 1) for m in self.modalities})

    def forward(self, inputs, masks):
        toks, pads, probes = [], [], []
        extra = self.extras(inputs, masks)
        for i, m in enumerate(self.modalities):
            t = self.tokens(m, inputs[m], masks[m], extra.get(m))  # [B, T, d]
            probes.append(self.probes[m](masked_mean(t, masks[m])))
            toks.append(t + self.time + self.modality[:, i])
            pads.append(_padding(masks[m]))
        # Timestep-major sequence (t0: m1..mM, t1: …), [CLS] last.
        x = torch.stack(toks, dim=2).flatten(1, 2)
        pad = torch.stack(pads, dim=2).flatten(1, 2)
        cls = self.cls_token.expand(x.shape[0], -1, -1)
        x = torch.cat([x, cls], dim=1)
        pad = torch.cat([pad, torch.zeros_like(pad[:, :1])], dim=1)
        y = self.encoder(x, src_key_padding_mask=pad)
        return self.head(y[:, -1]).squeeze(-1), torch.cat(probes, dim=-1)


class _CrossBlock(nn.Module):
    """Queries cross-attend to keys/values, then a feed-forward; each residual + LayerNorm (post-norm)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.attn = nn.MultiheadAttention(cfg.d_model, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(cfg.d_model, cfg.ff_dim), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout), nn.Linear(cfg.ff_dim, cfg.d_model))
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.norm2 = nn.LayerNorm(cfg.d_model)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, q: Tensor, kv: Tensor, pad: Tensor) -> Tensor:
        a, _ = self.attn(q, kv, kv, key_padding_mask=pad, need_weights=False)
        q = self.norm1(q + self.drop(a))
        return self.norm2(q + self.drop(self.ff(q)))


class Bottleneck(_TokenModel):
    kind = "bottleneck"

    def __init__(self, cfg, shapes, normalization=None, timestep_ns=None):
        super().__init__(cfg, shapes, normalization=normalization, timestep_ns=timestep_ns)
        d = cfg.d_model
        self.cls = nn.ParameterDict({m: nn.Parameter(torch.randn(1, 1, d) * 0.02) for m in self.modalities})
        self.modal = nn.ModuleDict({m: _encoder(cfg, cfg.layers) for m in self.modalities})
        self.modality = nn.Parameter(torch.randn(1, len(self.modalities), 1, d) * 0.02)
        self.fsn = nn.Parameter(torch.randn(1, cfg.bottleneck_tokens, d) * 0.02)
        self.cross = nn.ModuleList([_CrossBlock(cfg) for _ in range(cfg.bottleneck_layers)])
        self.head = nn.Linear(d, 1)
        self.probes = nn.ModuleDict({m: nn.Linear(d, 1) for m in self.modalities})

    def aux_weight(self, ogm: bool = False) -> float:
        return float(self.cfg.aux_weight)

    def forward(self, inputs, masks):
        kvs, pads, probes = [], [], []
        extra = self.extras(inputs, masks)
        for i, m in enumerate(self.modalities):
            t = self.tokens(m, inputs[m], masks[m], extra.get(m)) + self.time
            B = t.shape[0]
            x = torch.cat([self.cls[m].expand(B, -1, -1), t], dim=1)  # [CLS] first, never masked
            pad = torch.cat([torch.zeros_like(_padding(masks[m][:, :1])), _padding(masks[m])], dim=1)
            y = self.modal[m](x, src_key_padding_mask=pad)
            probes.append(self.probes[m](y[:, 0]))
            kvs.append(y + self.modality[:, i])
            pads.append(pad)
        kv = torch.cat(kvs, dim=1)
        pad = torch.cat(pads, dim=1)
        b = self.fsn.expand(kv.shape[0], -1, -1)
        for blk in self.cross:
            b = blk(b, kv, pad)
        return self.head(b.mean(dim=1)).squeeze(-1), torch.cat(probes, dim=-1)


KINDS: dict[str, type[SlipModel]] = {"pool_mlp": PoolMLP, "rnn_fusion": RNNFusion, "transformer": Transformer, "bottleneck": Bottleneck}


def build_model(cfg: ModelConfig, shapes: dict[str, list[int]], normalization: dict | None = None,
                timestep_ns: int | None = None) -> SlipModel:
    """The model `cfg` describes for a dataset whose inputs have `shapes` (`dataset.info["inputs"]`: name → [T, ...]);
    `normalization` and `timestep_ns` (the dataset spec's, `model_for` passes them) are needed by `cfg.log_inputs`
    (the normalisation) and `cfg.lift` (both) only.
    Raises ConfigError (naming the field) for a config that cannot be built, before any training."""
    cfg.validate(list(shapes))
    ordered = [m for m in INPUT_ORDER if m in cfg.modalities]
    return KINDS[cfg.kind](cfg, _check_shapes(ordered, shapes), normalization=normalization, timestep_ns=timestep_ns)


def model_for(cfg: ModelConfig, dataset) -> SlipModel:
    """`build_model` for `dataset` (a `data.Dataset`, already `for_split` the run's rule): its input shapes and the
    normalisation its ft / proprio are standardised with, and its timestep."""
    return build_model(cfg, dataset.info["inputs"], normalization=dataset.spec.get("normalization"),
                       timestep_ns=dataset.spec.get("timestep_ns"))


class ExportWrapper(nn.Module):
    """Positional form for ONNX export: `forward(x_1, mask_1, x_2, mask_2, …)` in `model.modalities` order →
    `(slip_logit [B], probe_logits [B, M])`. `input_names()` gives `<name>`, `<name>_mask`: the exported model's input names (`export.py`)."""

    def __init__(self, model: SlipModel):
        super().__init__()
        self.model = model

    def input_names(self) -> list[str]:
        return [n for m in self.model.modalities for n in (m, f"{m}_mask")]

    def forward(self, *args: Tensor) -> tuple[Tensor, Tensor]:
        ms = self.model.modalities
        inputs = {m: args[2 * i] for i, m in enumerate(ms)}
        masks = {m: args[2 * i + 1] for i, m in enumerate(ms)}
        return self.model(inputs, masks)
