"""Per-timestep encoders: one window timestep of one input → one feature vector.

Every encoder maps `[N, *shape]` (one timestep's tensor, README "Tensor layout", with the window's
timesteps folded into N) to `[N, out_dim]` and has an `out_dim` attribute.

- `ImageCNN`: the proposal's lightweight 2D CNN (R2 §4.2) over the F1 frames stacked on channels.
- `SeriesCNN`: the proposal's 1D CNN over the F2 F/T readings of a timestep (R2 §4.2).
- `ProprioMLP`: a small MLP over the 15 proprioception values.
- `FtFeaturizer`: the LSTM baselines' featurizer (R2 §2.1.3–2.1.4: flatten, Linear → ReLU → Dropout(0.1)
  into 256), used by `rnn_fusion` and `pool_mlp` for `ft` and `proprio`.
- `FrozenBackbone` + `FrameEncoder`: a frozen pretrained image backbone (R2 §2.1.1: ResNet-50) loaded from a
  local state-dict file, applied per frame; `FeatureCache` runs the backbone once per distinct frame.

Everything here except the cache is ONNX-exportable (static shapes apart from the batch axis).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from pathlib import Path

import torch
from torch import Tensor, nn

from .config import ConfigError

FT_FEATURES = 256  # R2 §2.1.3: "featurize that into a 256-dim vector"


def _groups(ch: int) -> int:
    for g in (8, 4, 2):
        if ch % g == 0:
            return g
    return 1


class ImageCNN(nn.Module):
    """`[N, 3·F1, H, W]` → `[N, out]`: conv3×3 stride 2 → GroupNorm → ReLU per block, global average pool, Linear.

    GroupNorm rather than BatchNorm: the statistics do not depend on the batch, so masked (all-zero) timesteps
    folded into a training batch do not shift them and training (batch 200) and serving (batch 1) agree."""

    def __init__(self, in_ch: int, out: int, widths: tuple[int, ...] = (16, 32, 64)):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_ch
        for w in widths:
            layers += [nn.Conv2d(c, w, 3, stride=2, padding=1, bias=False), nn.GroupNorm(_groups(w), w), nn.ReLU(inplace=True)]
            c = w
        self.features = nn.Sequential(*layers)
        self.fc = nn.Linear(c, out)
        self.out_dim = out

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.features(x).mean(dim=(2, 3)))


class SeriesCNN(nn.Module):
    """`[N, F2, 6]` → `[N, out]`: two conv1d(k=3) → ReLU over the F2 readings, mean over readings, Linear."""

    def __init__(self, channels: int, out: int, width: int = 32):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(channels, width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv1d(width, width, 3, padding=1), nn.ReLU(inplace=True),
        )
        self.fc = nn.Linear(width, out)
        self.out_dim = out

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.net(x.transpose(1, 2)).mean(dim=2))


class ProprioMLP(nn.Module):
    """`[N, 15]` → `[N, out]`: Linear → ReLU → Linear."""

    def __init__(self, in_dim: int, out: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out))
        self.out_dim = out

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class FtFeaturizer(nn.Module):
    """The LSTM baselines' featurizer: flatten (`[N, F2, 6]` or `[N, 15]`) → Linear → ReLU → Dropout → `[N, out]`."""

    def __init__(self, in_dim: int, out: int = FT_FEATURES, dropout: float = 0.1):
        super().__init__()
        self.net = nn.Sequential(nn.Flatten(1), nn.Linear(in_dim, out), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.out_dim = out

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


# --- Pretrained backbones -------------------------------------------------------------------------------------


class _Bottleneck(nn.Module):
    """torchvision's ResNet v1.5 Bottleneck (stride on the 3×3 conv); parameter names match its state dict."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + idt)


class ResNet50(nn.Module):
    """ResNet-50 without its classifier: `[N, 3, H, W]` → `[N, 2048]` (global average pool). Loads a torchvision
    `resnet50().state_dict()` (the `fc.*` keys are ignored). H, W ≥ 32 (no resizing is done)."""

    out_dim = 2048

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = 64
        for i, (planes, blocks, stride) in enumerate([(64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2)]):
            down = nn.Sequential(nn.Conv2d(inplanes, planes * 4, 1, stride=stride, bias=False), nn.BatchNorm2d(planes * 4))
            layer = [_Bottleneck(inplanes, planes, stride, down)]
            inplanes = planes * 4
            layer += [_Bottleneck(inplanes, planes) for _ in range(blocks - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return x.mean(dim=(2, 3))


BACKBONES = ("resnet50", "clip_vitl14", "t3")
_EXPECTED = {
    "clip_vitl14": "a state dict (torch.save(visual.state_dict())) of the OpenCLIP ViT-L/14 visual tower",
    "t3": "a state dict (torch.save(encoder.state_dict())) of the T3-large tactile encoder",
}


def _load_state_dict(path: Path) -> dict[str, Tensor]:
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 — any unreadable file is a config error
        raise ConfigError(f"model.encoder_weights: {path}: not a torch state-dict file loadable with weights_only=True ({e})") from None
    if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, Tensor) for v in sd.values()):
        raise ConfigError(f"model.encoder_weights: {path}: not a state dict (a dict of parameter name → tensor)")
    return {k.removeprefix("module."): v for k, v in sd.items()}


class FrozenBackbone(nn.Module):
    """A frozen pretrained image backbone, `[N, 3, H, W]` (pixel/255, RGB) → `[N, out_dim]`, loaded from a local
    state-dict file (`torch.load(weights_only=True)`; never downloads). The ImageNet normalisation is applied
    inside. Always in eval mode (its BatchNorm statistics stay the pretrained ones); no parameter trains.

    `resnet50`: a torchvision-format ResNet-50 state dict. `clip_vitl14`, `t3`: their architectures are not
    defined here yet → ConfigError saying what file would be expected."""

    def __init__(self, name: str, weights_path: str | Path | None):
        super().__init__()
        if name not in BACKBONES:
            raise ConfigError(f"model.encoder: unknown backbone {name!r} (one of {', '.join(BACKBONES)})")
        if not weights_path:
            raise ConfigError(f"model.encoder_weights: encoder {name!r} needs a local weight file")
        path = Path(weights_path)
        if not path.is_file():
            raise ConfigError(f"model.encoder_weights: {path}: no such file")
        if name != "resnet50":
            raise ConfigError(f"model.encoder: {name!r} is not implemented in temu_models.encoders: it would expect "
                              f"{_EXPECTED[name]}; use 'resnet50' (a torchvision ResNet-50 state dict) or 'cnn'")
        self.name = name
        self.net = ResNet50()
        sd = {k: v for k, v in _load_state_dict(path).items() if not k.startswith("fc.")}
        missing, unexpected = self.net.load_state_dict(sd, strict=False)
        if missing or unexpected:
            raise ConfigError(f"model.encoder_weights: {path}: not a torchvision ResNet-50 state dict "
                              f"(missing {missing[:3]}{'…' if len(missing) > 3 else ''}, "
                              f"unexpected {unexpected[:3]}{'…' if len(unexpected) > 3 else ''})")
        self.out_dim = self.net.out_dim
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)
        for p in self.parameters():
            p.requires_grad_(False)
        self.net.eval()

    def train(self, mode: bool = True) -> "FrozenBackbone":
        super().train(mode)
        self.net.eval()
        return self

    def forward(self, x: Tensor) -> Tensor:
        return self.net((x - self.mean) / self.std)


class FeatureCache:
    """Memoises a frozen per-frame feature function: `cache(frames [N, ...]) → [N, D]`, computing `fn` only on
    frames not seen before (keyed by a BLAKE2b hash of the frame's shape and float32 bytes; features are kept on
    the CPU, least recently used evicted beyond `max_items`; 200k ResNet-50 features ≈ 1.6 GB). Training-time only: not
    traceable."""

    def __init__(self, fn, max_items: int = 200_000):
        self.fn = fn
        self.max_items = max_items
        self.store: OrderedDict[bytes, Tensor] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self.store)

    @staticmethod
    def key(frame) -> bytes:
        a = frame.detach().to("cpu", torch.float32).contiguous().numpy()
        h = hashlib.blake2b(repr(a.shape).encode(), digest_size=16)
        h.update(a.tobytes())
        return h.digest()

    def __call__(self, frames: Tensor) -> Tensor:
        flat = frames.detach().to("cpu", torch.float32).contiguous()
        keys = [self.key(f) for f in flat]
        todo: dict[bytes, int] = {}
        for i, k in enumerate(keys):
            if k in self.store:
                self.store.move_to_end(k)
            elif k not in todo:
                todo[k] = i
        self.misses += len(todo)
        self.hits += len(keys) - len(todo)
        computed: dict[bytes, Tensor] = {}
        if todo:
            idx = torch.tensor(list(todo.values()), device=frames.device)
            with torch.no_grad():
                feats = self.fn(frames.detach().index_select(0, idx)).detach().to("cpu")
            for j, k in enumerate(todo):
                computed[k] = feats[j].clone()
                self.store[k] = computed[k]
        out = torch.stack([computed[k] if k in computed else self.store[k] for k in keys])
        while len(self.store) > self.max_items:
            self.store.popitem(last=False)
        return out.to(frames.device)


class FrameEncoder(nn.Module):
    """`[N, 3·F1, H, W]` → `[N, D]`: a per-frame backbone on each of the F1 stacked frames, averaged over frames.
    With `cache` set (`enable_cache()`), eager calls go through a `FeatureCache`; traced/exported calls never do."""

    def __init__(self, backbone: nn.Module, frames: int):
        super().__init__()
        self.backbone = backbone
        self.frames = frames
        self.out_dim = backbone.out_dim
        self.cache: FeatureCache | None = None

    def enable_cache(self, max_items: int = 200_000) -> FeatureCache:
        self.cache = FeatureCache(self.backbone, max_items)
        return self.cache

    def forward(self, x: Tensor) -> Tensor:
        c, h, w = x.shape[1] // self.frames, x.shape[2], x.shape[3]
        f = x.reshape(-1, c, h, w)
        if self.cache is not None and not torch.compiler.is_compiling():
            y = self.cache(f)
        else:
            y = self.backbone(f)
        return y.reshape(-1, self.frames, self.out_dim).mean(dim=1)
