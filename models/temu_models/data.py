"""Reading a `temu dataset build` folder (layout: README "The dataset builder").

Both layouts the builder writes are read: `frames` (dataset version 2: each prepared frame once under
`frames/<input>/`, windows as frame indices plus raw `ft` / `proprio`) and `rows` (version 1: every window as
the model's float32 tensors). Either way everything is loaded into memory as numpy arrays, one per input:
`inputs[name]` float32 `[N, *shape]` — the same values for both layouts, bit for bit —, `masks[name]` float32
`[N, T]`, `labels` float32 `[N]`, plus the split columns and episode metadata. A PoseIt-sized dataset of
decision windows is ~1 GB in memory at the default spec.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from . import INPUT_ORDER


# Window columns loaded into `Dataset.meta` only when the dataset has them (older builds lack `phase`):
# `phase` utf8, the episode's phase at the window's last nanosecond (`none`, `grasping`, `pose`, `stability`,
# `retract`, `release`); `time_to_onset_ns` int64 (null), `slip_onset_ns - end_ns`; `slipping` bool (null) and
# `since_slip_ns` int64 (null), the simulator's slip state at the window's last nanosecond (objects, None = null);
# `reference_found` bool, whether the window found its pre-contact reference.
OPTIONAL_META = ("phase", "time_to_onset_ns", "observable_oracle_p_unstable", "slipping", "since_slip_ns", "reference_found")


class DatasetError(ValueError):
    """A dataset folder that cannot be used; the message names the file."""


@dataclass
class Dataset:
    root: Path
    spec: dict
    info: dict
    inputs: dict[str, np.ndarray]
    masks: dict[str, np.ndarray]
    labels: np.ndarray
    splits: dict[str, np.ndarray]  # rule → array of "train" | "val" | "test"
    meta: dict[str, np.ndarray] = field(default_factory=dict)  # robot, episode, object, pose, kind, oracle_p_unstable, phase?, …
    hash: str = ""
    # Frames layout: the raw `ft` / `proprio` values, and per split rule the spec whose normalisation comes from
    # that rule's training windows (`specs/<rule>.json`). `normalized_for` names the rule whose statistics
    # `inputs` are standardised with (None: a dataset without per-split specs; `spec.json` is the random split's).
    raw: dict[str, np.ndarray] = field(default_factory=dict)
    split_specs: dict[str, dict] = field(default_factory=dict)
    normalized_for: str | None = None
    # `load(..., pre_decision_ns=W)`: besides the decision windows, the sliding windows that end less than W ns
    # before their episode's decision point (training augmentation: the same outcome seen from slightly earlier,
    # as the live windowing service's last window before the stability start is). They are training rows only:
    # `split(rule, "val" | "test")` keeps the decision windows. 0: no such rows.
    pre_decision_ns: int = 0

    @property
    def names(self) -> list[str]:
        return [n for n in INPUT_ORDER if n in self.inputs]

    def __len__(self) -> int:
        return len(self.labels)

    def select(self, idx: np.ndarray) -> "Dataset":
        """The rows `idx` (indices or a boolean mask)."""
        return Dataset(
            root=self.root,
            spec=self.spec,
            info=self.info,
            inputs={k: v[idx] for k, v in self.inputs.items()},
            masks={k: v[idx] for k, v in self.masks.items()},
            labels=self.labels[idx],
            splits={k: v[idx] for k, v in self.splits.items()},
            meta={k: v[idx] for k, v in self.meta.items()},
            hash=self.hash,
            raw={k: v[idx] for k, v in self.raw.items()},
            split_specs=self.split_specs,
            normalized_for=self.normalized_for,
            pre_decision_ns=self.pre_decision_ns,
        )

    def for_split(self, rule: str) -> "Dataset":
        """The dataset with `ft` / `proprio` standardised with the statistics of `rule`'s training windows and
        that rule's spec (what a model trained on `rule` must embed): no test window's values leak into the
        normalisation. A dataset without per-split specs (rows layout, or a spec that came with its own
        normalisation) is returned as it is."""
        if not self.split_specs or rule == self.normalized_for:
            return self
        if rule not in self.split_specs:
            raise DatasetError(f"{self.root}: no spec for split rule {rule!r} (have {', '.join(self.split_specs)})")
        spec = self.split_specs[rule]
        inputs = dict(self.inputs)
        for name, raw in self.raw.items():
            inputs[name] = _standardised(name, raw, self.masks[name], spec)
        info = {**self.info, "spec_id": self.info["split_specs"][rule]}
        return Dataset(root=self.root, spec=spec, info=info, inputs=inputs, masks=self.masks, labels=self.labels,
                       splits=self.splits, meta=self.meta, hash=self.hash, raw=self.raw,
                       split_specs=self.split_specs, normalized_for=rule, pre_decision_ns=self.pre_decision_ns)

    def split(self, rule: str, part: str) -> "Dataset":
        """The rows of `part` under split rule `rule`; with pre-decision windows, val and test hold only the
        decision windows (what every score is defined on)."""
        if rule not in self.splits:
            raise DatasetError(f"{self.root}: no split rule {rule!r} (have {', '.join(self.splits)})")
        rows = self.splits[rule] == part
        if self.pre_decision_ns and part != "train":
            rows &= self.meta["kind"] == "decision"
        return self.select(rows)

    def means(self) -> dict[str, np.ndarray]:
        """Per-input mean over unmasked timesteps, shape `shape[1:]` — the
        dataset means the seeds' hide-modality protocol imputes (R3 §2.1)."""
        out = {}
        for n, x in self.inputs.items():
            m = self.masks[n].astype(bool)
            out[n] = x[m].mean(axis=0).astype(np.float32) if m.any() else np.zeros(x.shape[2:], np.float32)
        return out


def dataset_hash(root: Path) -> str:
    """sha256 over spec.json, dataset.json, the window files and (frames layout) the frame files (names and
    bytes) — dataset.json without its `archive` entry (the path the archive was read from, which says where a
    build ran, not what it holds), so the same archive built into the same dataset hashes the same wherever
    both lie (the report reuses finished runs by this hash)."""
    h = hashlib.sha256()
    files = ([root / "spec.json", root / "dataset.json"] + sorted((root / "specs").glob("*.json"))
             + sorted((root / "windows").glob("part-*.parquet")))
    files += sorted((root / "frames").glob("*/part-*.parquet"))
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() if f.parent.parent.name == "frames" else f.name.encode())
        if f == root / "dataset.json":
            info = json.loads(f.read_text())
            info.pop("archive", None)
            h.update(json.dumps(info, sort_keys=True, separators=(",", ":")).encode())
            continue
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def read_frames(root: Path, name: str) -> np.ndarray:
    """The frames layout's `frames/<name>/` table as uint8 `[N, 3, H, W]` (row i is the frame a window's index
    i names; rows count over the part files in name order)."""
    parts = sorted((root / "frames" / name).glob("part-*.parquet"))
    if not parts:
        return np.zeros((0, 0, 0, 0), np.uint8)
    t = pq.read_table(parts, columns=["pixels"])
    shape = json.loads(t.schema.field("pixels").metadata[b"temu.shape"])
    px = t["pixels"].combine_chunks()
    plane = int(np.prod(shape))
    if px.type.byte_width != plane:
        raise DatasetError(f"{root / 'frames' / name}: pixels of {px.type.byte_width} bytes, shape {shape} needs {plane}")
    data = np.frombuffer(px.buffers()[1], dtype=np.uint8, count=len(px) * plane, offset=px.offset * plane)
    return data.reshape(len(px), *shape)


def _image_values(root: Path, name: str, shape: list[int], table, mask: np.ndarray) -> np.ndarray:
    """An image input `[N, T, 3F, H, W]` float32 from frame indices, exactly as the windowing core's
    `WindowInput::values`: pixel/255 in float32, minus reference/255 at present timesteps where the window
    has a reference, 0 at masked timesteps."""
    T, C, H, W = shape
    F = C // 3
    idx = table[name + "_frames"].combine_chunks().values.to_numpy(zero_copy_only=False).reshape(-1, T, F)
    ref = table[name + "_reference"].to_numpy()
    frames = read_frames(root, name)
    n = idx.shape[0]
    if n and (idx.max(initial=-1) >= len(frames) or ref.max(initial=-1) >= len(frames)):
        raise DatasetError(f"{root}: `{name}` names frame {max(idx.max(), ref.max())} of {len(frames)} stored")
    x = np.zeros((n, T, F, 3, H, W), np.float32)
    present = idx >= 0
    x[present] = frames[idx[present]].astype(np.float32) / np.float32(255)
    sub = (ref >= 0)[:, None] & (mask != 0)  # [N, T]: where the reference is subtracted
    if sub.any():
        r = np.zeros((n, 3, H, W), np.float32)
        r[ref >= 0] = frames[ref[ref >= 0]].astype(np.float32) / np.float32(255)
        rows, steps = np.nonzero(sub)
        x[rows, steps] = x[rows, steps] - r[rows][:, None]
    return x.reshape(n, T, C, H, W)


def _standardised(name: str, raw: np.ndarray, mask: np.ndarray, spec: dict) -> np.ndarray:
    """Raw `ft` / `proprio` values standardised with the spec's normalisation, `(v - mean) / std` in float32
    at present timesteps (masked ones stay 0), as the windowing core computes them."""
    x = raw.astype(np.float32, copy=True)
    norm = spec.get("normalization")
    if norm is None:
        return x
    mean = np.asarray(norm[f"{name}_mean"], np.float32)
    std = np.asarray(norm[f"{name}_std"], np.float32)
    present = mask != 0
    x[present] = (x[present] - mean) / std
    return x


def _pre_decision_rows(table, kind: np.ndarray, within_ns: int) -> np.ndarray:
    """Of a windows table (its `kind` column as an array): the decision windows, and the sliding windows whose end
    lies in `[decision end - within_ns, decision end)` of their episode (a labelled episode has exactly one
    decision window, at the start of its stability phase)."""
    robot = np.asarray(table["robot"].to_pylist(), dtype=object)
    episode = table["episode"].to_numpy()
    end = table["end_ns"].to_numpy().astype(np.int64)
    decision = {(r, int(e)): int(t) for r, e, t, k in zip(robot, episode, end, kind) if k == "decision"}
    known = np.array([(r, int(e)) in decision for r, e in zip(robot, episode)], bool)
    at = np.array([decision.get((r, int(e)), 0) for r, e in zip(robot, episode)], np.int64)
    before = (kind == "sliding") & known & (end < at) & (end >= at - within_ns)
    return (kind == "decision") | before


def load_for(root: str | Path, cfg) -> Dataset:
    """The dataset a run config trains on: the decision windows, plus the pre-decision windows its
    `train.pre_decision_ms` asks for."""
    return load(root, pre_decision_ns=cfg.train.pre_decision_ns)


def load(root: str | Path, kinds: tuple[str, ...] = ("decision",), with_hash: bool = True,
         pre_decision_ns: int = 0, robots: tuple[str, ...] | None = None) -> Dataset:
    """Loads the windows of the given kinds (`decision`, `sliding`). With `pre_decision_ns` > 0 (a dataset built
    with `--sliding`; `kinds` is then not used): the decision windows and, as extra training rows, the sliding
    windows ending less than that many ns before their episode's decision point (`Dataset.pre_decision_ns`).
    `robots`: only those robots' windows (a large sliding dataset scored robot by robot, within memory)."""
    root = Path(root)
    for f in ("spec.json", "dataset.json"):
        if not (root / f).is_file():
            raise DatasetError(f"{root / f}: missing — is {root} a `temu dataset build` output?")
    spec = json.loads((root / "spec.json").read_text())
    info = json.loads((root / "dataset.json").read_text())
    parts = sorted((root / "windows").glob("part-*.parquet"))
    if not parts:
        raise DatasetError(f"{root / 'windows'}: no window files")
    if isinstance(robots, str):
        raise TypeError("robots: a tuple of robot ids, not one string")
    if robots is not None and not robots:
        raise DatasetError(f"{root}: robots=() selects no windows")
    # Only those robots' rows are read (the frames are still read whole: the windows index them).
    table = pq.read_table(parts, filters=[("robot", "in", list(robots))] if robots is not None else None)
    if pre_decision_ns < 0:
        raise DatasetError(f"pre_decision_ns must be >= 0, not {pre_decision_ns}")
    kind = np.asarray(table["kind"].to_pylist(), dtype=object)
    if pre_decision_ns:
        if not (kind == "sliding").any():
            raise DatasetError(f"{root}: pre-decision windows need sliding windows: build it with "
                               "`temu dataset build --sliding`")
        table = table.filter(_pre_decision_rows(table, kind, pre_decision_ns))
    else:
        table = table.filter(np.isin(kind, kinds))
    if table.num_rows == 0:
        raise DatasetError(f"{root}: no windows of kind {', '.join(kinds)}")
    shapes = info["inputs"]
    inputs, masks, raw = {}, {}, {}
    T = int(spec["timesteps"])
    layout = info.get("layout", "rows")
    if layout not in ("rows", "frames"):
        raise DatasetError(f"{root / 'dataset.json'}: unknown layout {layout!r} (this loader reads rows and frames)")
    for name in INPUT_ORDER:
        if name not in shapes:
            continue
        shape = [int(s) for s in shapes[name]]
        mask = table[name + "_mask"].combine_chunks().values.to_numpy(zero_copy_only=False).reshape(-1, T)
        if layout == "frames" and name + "_frames" in table.column_names:
            inputs[name] = _image_values(root, name, shape, table, mask)
        elif layout == "frames" and info.get("values", {}).get(name) == "raw":
            raw[name] = table[name].combine_chunks().values.to_numpy(zero_copy_only=False).reshape(-1, *shape)
            inputs[name] = _standardised(name, raw[name], mask, spec)
        else:
            inputs[name] = table[name].combine_chunks().values.to_numpy(zero_copy_only=False).reshape(-1, *shape).astype(np.float32, copy=False)
        masks[name] = mask.astype(np.float32)
    labels = table["label"].to_numpy().astype(np.float32)
    splits = {r: np.asarray(table[f"split_{r}"].to_pylist()) for r in ("random", "objects", "poses")}
    meta = {}
    for c in ("robot", "episode", "end_ns", "kind", "object", "pose", "force_level_n", "oracle_p_unstable", "slip_onset_ns"):
        meta[c] = np.asarray(table[c].to_pylist(), dtype=object if c in ("robot", "kind", "object") else None)
    # Columns newer builders write (the onset task's, and `reference_found`: whether the window found its
    # pre-contact reference, what arms a robot without episode events): loaded when present, absent otherwise.
    for c in OPTIONAL_META:
        if c in table.column_names:
            meta[c] = np.asarray(table[c].to_pylist(), dtype=object if c in ("phase", "observable_oracle_p_unstable", "slipping", "since_slip_ns") else None)
    split_specs = {}
    for rule, spec_id in (info.get("split_specs") or {}).items():
        path = root / "specs" / f"{rule}.json"
        if not path.is_file():
            raise DatasetError(f"{path}: missing — dataset.json names it (split_specs)")
        split_specs[rule] = json.loads(path.read_text())
    return Dataset(root=root, spec=spec, info=info, inputs=inputs, masks=masks, labels=labels, splits=splits, meta=meta,
                   hash=dataset_hash(root) if with_hash else "", raw=raw, split_specs=split_specs,
                   normalized_for="random" if split_specs else None, pre_decision_ns=int(pre_decision_ns))
