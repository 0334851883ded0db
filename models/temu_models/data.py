"""Reading a `temu dataset build` folder (layout: README "The dataset builder").

Everything is loaded into memory as numpy arrays, one per input:
`inputs[name]` float32 `[N, *shape]`, `masks[name]` float32 `[N, T]`,
`labels` float32 `[N]`, plus the split columns and episode metadata. A
PoseIt-sized dataset of decision windows is ~1 GB at the default spec.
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
# `retract`, `release`); `time_to_onset_ns` int64 (null), `slip_onset_ns - end_ns`.
OPTIONAL_META = ("phase", "time_to_onset_ns")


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
        )

    def split(self, rule: str, part: str) -> "Dataset":
        if rule not in self.splits:
            raise DatasetError(f"{self.root}: no split rule {rule!r} (have {', '.join(self.splits)})")
        return self.select(self.splits[rule] == part)

    def means(self) -> dict[str, np.ndarray]:
        """Per-input mean over unmasked timesteps, shape `shape[1:]` — the
        dataset means the seeds' hide-modality protocol imputes (R3 §2.1)."""
        out = {}
        for n, x in self.inputs.items():
            m = self.masks[n].astype(bool)
            out[n] = x[m].mean(axis=0).astype(np.float32) if m.any() else np.zeros(x.shape[2:], np.float32)
        return out


def dataset_hash(root: Path) -> str:
    """sha256 over spec.json, dataset.json and the window files (names and bytes)."""
    h = hashlib.sha256()
    files = [root / "spec.json", root / "dataset.json"] + sorted((root / "windows").glob("part-*.parquet"))
    for f in files:
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def load(root: str | Path, kinds: tuple[str, ...] = ("decision",), with_hash: bool = True) -> Dataset:
    """Loads the windows of the given kinds (`decision`, `sliding`)."""
    root = Path(root)
    for f in ("spec.json", "dataset.json"):
        if not (root / f).is_file():
            raise DatasetError(f"{root / f}: missing — is {root} a `temu dataset build` output?")
    spec = json.loads((root / "spec.json").read_text())
    info = json.loads((root / "dataset.json").read_text())
    parts = sorted((root / "windows").glob("part-*.parquet"))
    if not parts:
        raise DatasetError(f"{root / 'windows'}: no window files")
    table = pq.read_table(parts)
    kind = np.asarray(table["kind"].to_pylist())
    keep = np.isin(kind, kinds)
    table = table.filter(keep)
    if table.num_rows == 0:
        raise DatasetError(f"{root}: no windows of kind {', '.join(kinds)}")
    shapes = info["inputs"]
    inputs, masks = {}, {}
    T = int(spec["timesteps"])
    for name in INPUT_ORDER:
        if name not in shapes:
            continue
        shape = [int(s) for s in shapes[name]]
        inputs[name] = table[name].combine_chunks().values.to_numpy(zero_copy_only=False).reshape(-1, *shape).astype(np.float32, copy=False)
        masks[name] = table[name + "_mask"].combine_chunks().values.to_numpy(zero_copy_only=False).reshape(-1, T).astype(np.float32)
    labels = table["label"].to_numpy().astype(np.float32)
    splits = {r: np.asarray(table[f"split_{r}"].to_pylist()) for r in ("random", "objects", "poses")}
    meta = {}
    for c in ("robot", "episode", "end_ns", "kind", "object", "pose", "force_level_n", "oracle_p_unstable", "slip_onset_ns"):
        meta[c] = np.asarray(table[c].to_pylist(), dtype=object if c in ("robot", "kind", "object") else None)
    # Columns newer builders write (the onset task's): loaded when present, absent from `meta` otherwise.
    for c in OPTIONAL_META:
        if c in table.column_names:
            meta[c] = np.asarray(table[c].to_pylist(), dtype=object if c == "phase" else None)
    return Dataset(root=root, spec=spec, info=info, inputs=inputs, masks=masks, labels=labels, splits=splits, meta=meta,
                   hash=dataset_hash(root) if with_hash else "")
