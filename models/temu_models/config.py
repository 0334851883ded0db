"""Typed configs of a model and of a training run. Plain dataclasses: a run's
config is saved with its checkpoint and embedded in the exported ONNX model."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from . import IMAGE_INPUTS, INPUT_ORDER

MODEL_KINDS = ("pool_mlp", "rnn_fusion", "transformer", "bottleneck")
ENCODERS = ("cnn", "resnet50", "clip_vitl14", "t3")


class ConfigError(ValueError):
    """A config that cannot be trained; the message names the field."""


@dataclass
class ModelConfig:
    # pool_mlp: R2 §2.1 unimodal baselines (encoder → masked mean pool → MLP).
    # rnn_fusion: R2 §2.2–2.3 concatenation through an LSTM/GRU (R3 balanced projections optional).
    # transformer: R2 §4.2.1 vanilla multimodal transformer. bottleneck: R2 §4.2.2 (Nagrani et al.).
    kind: str = "bottleneck"
    modalities: list[str] = field(default_factory=lambda: ["tactile", "rgb", "ft"])
    # Image encoder: the proposal's lightweight CNN trained from scratch, or a frozen
    # pretrained backbone loaded from a local weight file (never downloaded).
    encoder: str = "cnn"
    encoder_weights: str | None = None
    # Image inputs whose frames also enter the encoder as their difference to the previous timestep's (motion:
    # a slide of the contact under the gel moves the imprint, which a per-frame, translation-invariant encoder
    # cannot see); the `cnn` encoder only.
    motion: list[str] | None = None
    # Series inputs (`ft`, `proprio`) whose readings also enter the encoder as their difference to the window's first
    # present timestep (tare: a wrist F/T sensor is zeroed before the grasp, so the object's weight and the lift
    # show as a step, not under the sensor's per-episode bias; for proprio, how far the fingers and joints moved).
    tare: list[str] | None = None
    # Series inputs (`ft`, `proprio`) whose readings also enter the encoder on a signed log scale,
    # sign(v)·log1p(|v| / (0.1 std)) of the raw value v (and of the tared difference when the input is tared): the
    # physics of a slip is a ratio (friction · grip force against weight · lever arm), a sum on a log scale, which a
    # linearly standardised input leaves the network to build. The raw value comes back from the standardised input
    # through the dataset's normalisation, which the model keeps as a buffer (`models.model_for`).
    log_inputs: list[str] | None = None
    # The F/T lift step as 3 extra channels of every F/T reading: the mean force (Fx, Fy, Fz, newtons) LIFT_S after
    # the gripper closes minus at its closing (`probe.lift_step`; in the graph `models.lift_step`) — the object's
    # weight once lifted, before the pose turns the tool; the closing is read from proprio's measured grip force,
    # so it needs `ft` and `proprio` among the modalities and the dataset's normalisation and timestep.
    lift: bool = False
    # With `lift`: 2 extra channels of every proprio reading, the grip margin of the measured grip force and of the
    # command against the lift step's weight (log F − log(max(lift Fz, 0) + 0.1 N); `models.grip_margin`). Whether
    # a grasp holds turns on that product of two modalities (friction · grip force against weight): on the default
    # dataset the models follow the command and hardly the weight, and a gradient-boosted probe gains from it.
    margin: bool = False
    embed_dim: int = 128
    mlp_hidden: int = 128
    dropout: float = 0.3
    # rnn_fusion
    rnn: str = "lstm"
    bidirectional: bool = True
    rnn_layers: int = 2
    rnn_hidden: int = 500
    rnn_dropout: float = 0.1
    # Balanced projections (R3 modification 1): modality → projected width before fusion.
    projections: dict[str, int] | None = None
    # transformers
    d_model: int = 64
    heads: int = 4
    layers: int = 2
    ff_dim: int = 128
    bottleneck_tokens: int = 4
    bottleneck_layers: int = 2
    aux_weight: float = 0.1

    def validate(self, available: list[str] | None = None) -> None:
        if self.kind not in MODEL_KINDS:
            raise ConfigError(f"model.kind: unknown kind {self.kind!r} (one of {', '.join(MODEL_KINDS)})")
        if not self.modalities:
            raise ConfigError("model.modalities: at least one modality is needed")
        for m in self.modalities:
            if m not in INPUT_ORDER:
                raise ConfigError(f"model.modalities: unknown modality {m!r} (one of {', '.join(INPUT_ORDER)})")
            if available is not None and m not in available:
                raise ConfigError(f"model.modalities: {m!r} is not in the dataset (it has {', '.join(available)})")
        if len(set(self.modalities)) != len(self.modalities):
            raise ConfigError("model.modalities: listed twice")
        if self.encoder not in ENCODERS:
            raise ConfigError(f"model.encoder: unknown encoder {self.encoder!r} (one of {', '.join(ENCODERS)})")
        if self.encoder != "cnn":
            if not self.encoder_weights:
                raise ConfigError(f"model.encoder_weights: encoder {self.encoder!r} needs a local weight file")
            if not Path(self.encoder_weights).is_file():
                raise ConfigError(f"model.encoder_weights: {self.encoder_weights}: no such file")
        for m in self.motion or []:
            if m not in self.modalities or m not in IMAGE_INPUTS:
                raise ConfigError(f"model.motion: {m!r} is not one of the model's image modalities")
            if self.encoder != "cnn":
                raise ConfigError("model.motion: needs the cnn encoder")
        for field in ("tare", "log_inputs"):  # both transform a series input in its encoder
            listed = getattr(self, field) or []
            for m in listed:
                if m not in self.modalities or m in IMAGE_INPUTS:
                    raise ConfigError(f"model.{field}: {m!r} is not one of the model's series modalities (ft, proprio)")
            if len(set(listed)) != len(listed):
                raise ConfigError(f"model.{field}: listed twice")
        if self.lift and not {"ft", "proprio"} <= set(self.modalities):
            raise ConfigError("model.lift: needs ft and proprio among the modalities (the F/T step from the "
                              "gripper's closing)")
        if self.margin and not self.lift:
            raise ConfigError("model.margin: needs model.lift (the margin is of the grip force against the lift step)")
        if self.rnn not in ("lstm", "gru"):
            raise ConfigError(f"model.rnn: {self.rnn!r} is not lstm or gru")
        if self.projections is not None:
            for m in self.projections:
                if m not in self.modalities:
                    raise ConfigError(f"model.projections: {m!r} is not one of the model's modalities")
        if self.d_model % self.heads != 0:
            raise ConfigError("model.d_model must be a multiple of model.heads")
        for name in ("embed_dim", "mlp_hidden", "rnn_layers", "rnn_hidden", "d_model", "heads", "layers", "ff_dim",
                     "bottleneck_tokens", "bottleneck_layers"):
            if getattr(self, name) < 1:
                raise ConfigError(f"model.{name} must be at least 1")
        if self.kind == "pool_mlp" and len(self.modalities) != 1:
            raise ConfigError("model.modalities: pool_mlp is a unimodal baseline: give exactly one modality")


@dataclass
class TrainConfig:
    """The seeds' recipe (R2 Table 1) and R3's modifications."""

    split: str = "random"  # random | objects | poses
    seed: int = 0
    iterations: int = 600
    batch_size: int = 200
    lr: float = 0.01
    momentum: float = 0.9
    weight_decay: float = 0.01
    step_at: int = 300
    gamma: float = 0.1
    # Deferred re-sampling: class-balanced sampling from `drs_start` with strength sigma.
    drs: bool = True
    drs_start: int = 400
    drs_sigma: float = 0.5
    # R3 §3.1.1 two-stage: pretrain without DRS, then fine-tune the head with DRS.
    two_stage: bool = False
    # On-the-fly gradient modulation (R3): per-modality probes, k = 1 - tanh(alpha * rho) when rho > 1.
    ogm: bool = False
    ogm_alpha: float = 0.5
    # Modality dropout: with this probability per training window, one modality (chosen uniformly)
    # is replaced by its dataset mean with every timestep marked present — the seeds' hide-modality
    # protocol (R3 §2.1), which is also what the inference service's degraded mode feeds the model
    # when a sensor dies. 0 = off.
    modality_dropout: float = 0.0
    # Which modality a hit window loses: relative weights by name (a modality not listed is never hidden);
    # None = uniform over the model's modalities. Weighting the dominant inputs (on the default simulator
    # proprio and tactile, whose hide-one drops are the only large ones) makes the fusion learn the others.
    modality_dropout_weights: dict[str, float] | None = None
    # How many modalities a hit window loses (drawn without replacement by the weights); at least one stays.
    modality_dropout_count: int = 1
    # Pre-decision windows: also train on the sliding windows that end less than this many ms before their
    # episode's decision point, labelled with its outcome (the dataset built with `--sliding`, loaded with
    # `data.load(D, pre_decision_ns=...)`; `data.load_for(D, cfg)` does both). The live windowing service's last
    # window before the stability start ends 0 to one hop earlier than the offline decision window; these rows
    # teach the model exactly that shift and multiply the few training episodes. Val and test stay the decision
    # windows. 0 = off.
    pre_decision_ms: float = 0.0
    # tau-normalisation of a two-logit head's class weights.
    tau_norm: bool = False
    tau: float = 1.0
    device: str = "cpu"
    log_every: int = 50

    def validate(self, modalities: list[str] | None = None) -> None:
        """Refuses bad values; with the model's `modalities`, also dropout weights of other modalities and a
        `modality_dropout_count` that would hide every modality."""
        if self.split not in ("random", "objects", "poses"):
            raise ConfigError(f"train.split: {self.split!r} is not random, objects or poses")
        for name in ("iterations", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.{name} must be at least 1")
        if not self.lr > 0:
            raise ConfigError("train.lr must be positive")
        if not 0.0 <= self.drs_sigma <= 1.0:
            raise ConfigError("train.drs_sigma must be in [0, 1]")
        if not 0.0 <= self.modality_dropout <= 1.0:
            raise ConfigError("train.modality_dropout must be in [0, 1]")
        w = self.modality_dropout_weights
        if w is not None:
            if not isinstance(w, dict) or not w:
                raise ConfigError("train.modality_dropout_weights must be an object of modality → weight")
            for name, v in w.items():
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                    raise ConfigError(f"train.modality_dropout_weights: {name!r}: the weight must be a number >= 0, "
                                      f"not {v!r}")
                if modalities is not None and name not in modalities:
                    raise ConfigError(f"train.modality_dropout_weights: {name!r} is not one of the model's "
                                      f"modalities ({', '.join(modalities)})")
        if isinstance(self.modality_dropout_count, bool) or not isinstance(self.modality_dropout_count, int) \
                or self.modality_dropout_count < 1:
            raise ConfigError("train.modality_dropout_count must be an integer >= 1")
        if modalities is not None and self.modality_dropout > 0 and len(modalities) > 1:
            hideable = len(modalities) if w is None else sum(1 for m in modalities if w.get(m, 0) > 0)
            if hideable == 0:
                raise ConfigError("train.modality_dropout_weights: every weight is 0, nothing would be hidden")
            most = min(hideable, len(modalities) - 1)
            if self.modality_dropout_count > most:
                raise ConfigError(f"train.modality_dropout_count {self.modality_dropout_count}: at most {most} "
                                  f"(at least one of the {len(modalities)} modalities stays, and only those with "
                                  f"a weight > 0 are hidden)")
        if not self.pre_decision_ms >= 0.0:
            raise ConfigError("train.pre_decision_ms must be >= 0")

    @property
    def pre_decision_ns(self) -> int:
        return int(round(self.pre_decision_ms * 1e6))


@dataclass
class RunConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @staticmethod
    def from_dict(d: dict) -> "RunConfig":
        unknown = set(d) - {"model", "train"}
        if unknown:
            raise ConfigError(f"unknown config section(s): {', '.join(sorted(unknown))}")
        return RunConfig(model=_build(ModelConfig, d.get("model", {}), "model"),
                         train=_build(TrainConfig, d.get("train", {}), "train"))

    @staticmethod
    def load(path: str | Path) -> "RunConfig":
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as e:
            raise ConfigError(f"{p}: {e.strerror}") from None
        try:
            return RunConfig.from_dict(json.loads(text))
        except json.JSONDecodeError as e:
            raise ConfigError(f"{p}: not JSON: {e}") from None


def _build(cls, d: dict, section: str):
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ConfigError(f"{section}: unknown key(s) {', '.join(sorted(unknown))}")
    return cls(**d)
