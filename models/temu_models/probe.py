"""`temu-models probe`: how much each modality tells about the label, without training the big models.

Simple per-modality features of the decision windows (the window that ends where the shake starts), then a
logistic regression and a small gradient-boosted model on each modality alone, on all of them together and on
all but one (`all but X`: what the others cannot make up for when X is missing — R3 Table 4's hide-one ranking,
asked of the data rather than of a trained model),
scored on the test part of the random and the leave-objects-out splits (trained on train + val: the probes have
no hyper-parameters to choose). The features (one row per window; the window's last timestep is "now"):

| modality | features |
|---|---|
| `gripper` | grasp-force command, measured width and measured force at the last timestep (proprio 12–14) |
| `ft` | per-axis means of the last second's readings; the window's step (last second minus the window's first present second: mostly the tool's weight turning with the pose); the lift step (the force `LIFT_S` after the gripper closes minus at its closing: the object's weight, `lift_step`); torque magnitude; force spread within the last second (vibration) |
| `joints` | joint positions at the last timestep; mean |joint velocity| over the window |
| `rgb` | the first 16 principal components of the main camera's last frame |
| `tactile` | the first 16 principal components of the last (reference-subtracted) tactile frame; contact area (share of pixels that changed by more than 4 % of full scale); mean |change| inside it; shear proxy (mean |difference| between the last frame and the first one in contact: the markers' travel) |

PCA is fitted on the training part only. A target of the simulator-fidelity work: every single modality at most
75 % accurate, all together within 5 points of the observable oracle.

The leave-objects-out split holds out 4 objects for its test part, so its figures say as much about those 4
objects as about unseen objects in general (on the default dataset `all`, boosted, is 4.7 points under the
observable oracle pooled over 6 folds, from 7.3 under to 0.4 over fold by fold; on the by-weight candidate
simulator the 4 test objects say 3.5 points under, the 6 folds 11.7). `object_folds` asks the same question of
every object: the 26 objects are dealt into `k` folds (a permutation drawn from the seed, dealt round-robin),
each fold's windows are scored by probes fitted on the other folds' windows (PCA too), and the table gives the
accuracy pooled over all windows (each is tested exactly once) with the standard deviation over folds, and per
fold the gap between `all` and the observable oracle on the same windows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import CLOSED_N, GRIP_COMMAND, GRIP_FORCE, LIFT_S, MARGIN_FORCE_N, MARGIN_WEIGHT_N, lift_timesteps
from .data import Dataset, DatasetError
from .metrics import observable_oracle_accuracy, oracle_accuracy

MODALITIES = ("gripper", "ft", "joints", "rgb", "tactile")
OBJECT_FOLDS = 6
PCA_COMPONENTS = 16
CHANGED = 0.04  # tactile: |change| above 4 % of full scale counts as contact


def _last_present(mask: np.ndarray) -> np.ndarray:
    """Index of the last present timestep per row (0 when none is)."""
    T = mask.shape[1]
    rev = np.argmax(mask[:, ::-1] > 0, axis=1)
    return np.where(mask.any(axis=1), T - 1 - rev, 0)


def _first_present(mask: np.ndarray) -> np.ndarray:
    return np.argmax(mask > 0, axis=1)


def _at(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    return x[np.arange(len(x)), t]


def _raw_numeric(ds: Dataset, name: str) -> np.ndarray:
    """`ft` / `proprio` in physical units (the loader standardises them with the spec's constants)."""
    x = ds.inputs[name].astype(np.float64)
    norm = ds.spec.get("normalization")
    if norm is None:
        return x
    mean = np.asarray(norm[f"{name}_mean"], np.float64)
    std = np.asarray(norm[f"{name}_std"], np.float64)
    present = ds.masks[name] > 0
    x[present] = x[present] * std + mean
    return x


# Columns of `numeric_features`' gripper and ft features (the proprio layout's last three channels; ft: per window).
GRIPPER_COLUMNS = ("width", "force", "command")
FT_COLUMNS = (*(f"last {c}" for c in ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")),
              *(f"step {c}" for c in ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")),
              "torque", "spread Fx", "spread Fy", "spread Fz",
              *(f"lift {c}" for c in ("Fx", "Fy", "Fz")))


def lift_step(ds: Dataset) -> np.ndarray:
    """[N, 3]: the F/T force (mean of a timestep's readings, sensor frame) `LIFT_S` after the gripper closes minus
    at its closing — the object's weight once lifted, read before the pose turns the tool (the window's step,
    last second minus first, is mostly the tool's own weight turning with the pose: on the default dataset its
    z correlates with the object's weight at +0.16, this one at +0.96: `models/tools/probe_information.py`). The closing is the first timestep present
    in both `ft` and `proprio` with a measured grip force ≥ `CLOSED_N` (proprio's gripper force is read for the
    timing only); the later timestep is the last present F/T one up to `LIFT_S` after it (a window that ends
    sooner, or a gap, takes the one before); a window whose gripper never closes, or without proprio, has its first
    present F/T second as the closing. `models.lift_step` is the same in the model's graph (`model.lift`)."""
    steps = lift_timesteps(ds.spec.get("timestep_ns"))
    if steps is None:
        raise DatasetError(f"{ds.root}: the spec has no timestep_ns (the lift step is {LIFT_S} s after the closing)")
    f = _raw_numeric(ds, "ft")[..., :3].mean(axis=2)  # [N, T, 3]
    present = ds.masks["ft"] > 0
    closing = _first_present(ds.masks["ft"])
    if "proprio" in ds.inputs:
        closed = present & (ds.masks["proprio"] > 0) & (_raw_numeric(ds, "proprio")[:, :, GRIP_FORCE] >= CLOSED_N)
        closing = np.where(closed.any(axis=1), np.argmax(closed, axis=1), closing)
    t = np.arange(present.shape[1])[None, :]
    # The last present F/T timestep in [closing, closing + steps] (the closing itself when none later is).
    span = present & (t >= closing[:, None]) & (t <= closing[:, None] + steps)
    later = np.where(span.any(axis=1), present.shape[1] - 1 - np.argmax(span[:, ::-1], axis=1), closing)
    return _at(f, later) - _at(f, closing)


def grip_margin(ds: Dataset) -> np.ndarray:
    """[N, T, 2]: per timestep, log(max(F, MARGIN_FORCE_N)) − log(max(lift Fz, 0) + MARGIN_WEIGHT_N) of the measured
    grip force and of the command (proprio GRIP_FORCE, GRIP_COMMAND) against the window's `lift_step` — the grip
    force against the object's weight, what friction must make up for; zero where proprio is masked.
    `models.grip_margin` is the same in the model's graph (`model.margin`)."""
    p = _raw_numeric(ds, "proprio")[:, :, [GRIP_FORCE, GRIP_COMMAND]]
    weight = np.log(np.maximum(lift_step(ds)[:, 2], 0.0) + MARGIN_WEIGHT_N)
    out = np.log(np.maximum(p, MARGIN_FORCE_N)) - weight[:, None, None]
    return out * (ds.masks["proprio"] > 0)[..., None]


def numeric_features(ds: Dataset) -> dict[str, np.ndarray]:
    """The features that need no fitting: gripper (`GRIPPER_COLUMNS`), ft (`FT_COLUMNS`), joints, and tactile's
    area / intensity / shear."""
    out: dict[str, np.ndarray] = {}
    if "proprio" in ds.inputs:
        p = _raw_numeric(ds, "proprio")
        last = _at(p, _last_present(ds.masks["proprio"]))
        out["gripper"] = last[:, 12:15]
        out["joints"] = np.concatenate([last[:, :6], np.abs(p[:, :, 6:12]).mean(axis=1)], axis=1)
    if "ft" in ds.inputs:
        f = _raw_numeric(ds, "ft")  # [N, T, readings, 6]
        m = ds.masks["ft"]
        last = _at(f, _last_present(m))
        first = _at(f, _first_present(m))
        last_mean = last.mean(axis=1)
        step = last_mean - first.mean(axis=1)
        torque = np.linalg.norm(last_mean[:, 3:6], axis=1, keepdims=True)
        spread = last[:, :, :3].std(axis=1)
        out["ft"] = np.concatenate([last_mean, step, torque, spread, lift_step(ds)], axis=1)
    return out


def _last_frame(ds: Dataset, name: str) -> np.ndarray:
    """The last frame (3 channels) of the last present timestep, flattened."""
    x = ds.inputs[name]
    t = _last_present(ds.masks[name])
    step = _at(x, t)  # [N, F*3, H, W]
    return step[:, -3:].reshape(len(x), -1).astype(np.float64)


def _tactile_numeric(ds: Dataset) -> np.ndarray:
    x = ds.inputs["tactile"]
    m = ds.masks["tactile"]
    last = _at(x, _last_present(m))[:, -3:].astype(np.float64)  # [N, 3, H, W]
    changed = np.abs(last).max(axis=1) > CHANGED
    area = changed.mean(axis=(1, 2))
    inside = np.where(changed[:, None], np.abs(last), 0.0).sum(axis=(1, 2, 3)) / np.maximum(changed.sum(axis=(1, 2)) * 3, 1)
    # First timestep in contact: the first whose frame changed anywhere.
    frames = x[:, :, -3:].astype(np.float64)  # [N, T, 3, H, W]
    touched = (np.abs(frames).max(axis=(2, 3, 4)) > CHANGED) & (m > 0)
    first = np.where(touched.any(axis=1), np.argmax(touched, axis=1), _last_present(m))
    shear = np.abs(last - _at(frames, first)).mean(axis=(1, 2, 3))
    return np.stack([area, inside, shear], axis=1)


class _Pca:
    def __init__(self, k: int):
        self.k = k

    def fit(self, x: np.ndarray) -> "_Pca":
        self.mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - self.mean, full_matrices=False)
        self.components = vt[: self.k]
        return self

    def transform(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) @ self.components.T


def features(train: Dataset, test: Dataset) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per-modality feature matrices of both parts; PCA fitted on `train` only."""
    tr, te = numeric_features(train), numeric_features(test)
    if "rgb" in train.inputs:
        pca = _Pca(PCA_COMPONENTS).fit(_last_frame(train, "rgb"))
        tr["rgb"], te["rgb"] = pca.transform(_last_frame(train, "rgb")), pca.transform(_last_frame(test, "rgb"))
    if "tactile" in train.inputs:
        pca = _Pca(PCA_COMPONENTS).fit(_last_frame(train, "tactile"))
        tr["tactile"] = np.concatenate([pca.transform(_last_frame(train, "tactile")), _tactile_numeric(train)], axis=1)
        te["tactile"] = np.concatenate([pca.transform(_last_frame(test, "tactile")), _tactile_numeric(test)], axis=1)
    return tr, te


def _models(seed: int):
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    return {
        "logistic": lambda: make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=5000)),
        "boosted": lambda: HistGradientBoostingClassifier(max_iter=200, max_depth=3, learning_rate=0.05,
                                                          l2_regularization=1.0, random_state=seed),
    }


def _fit_and_score(train: Dataset, test: Dataset, seed: int) -> dict[str, dict[str, float]]:
    """group → probe → accuracy on `test` of the probes fitted on `train` (PCA too)."""
    tr, te = features(train, test)
    mods = [m for m in MODALITIES if m in tr]
    groups = {m: [m] for m in mods} | {"all": mods} | {f"all but {m}": [c for c in mods if c != m] for m in mods}
    rows: dict[str, dict[str, float]] = {}
    for name, make in _models(seed).items():
        for group, cols in groups.items():
            xtr = np.concatenate([tr[c] for c in cols], axis=1)
            xte = np.concatenate([te[c] for c in cols], axis=1)
            model = make().fit(xtr, train.labels.astype(int))
            rows.setdefault(group, {})[name] = float(np.mean(model.predict(xte) == test.labels.astype(int)))
    return rows


def _majority(labels: np.ndarray) -> float:
    return float(max(labels.mean(), 1 - labels.mean()))


def probe(ds: Dataset, splits=("random", "objects"), seed: int = 0, folds: int = OBJECT_FOLDS) -> dict:
    """Accuracy of each probe on each modality alone, on all together and on all but one, per split; plus both
    oracles. `folds` > 0: also the leave-objects-out cross-validation over that many object folds
    (`object_folds`, under `"object_folds"`)."""
    if folds:
        _folds(ds, folds, seed)  # refuse a bad fold count before the fixed splits' minute of fitting
    out: dict = {"dataset": str(ds.root), "dataset_hash": ds.hash, "seed": seed, "splits": {}}
    for rule in splits:
        part = ds.splits[rule]
        train, test = ds.select(part != "test"), ds.select(part == "test")
        out["splits"][rule] = {
            "n_train": len(train), "n_test": len(test), "majority": _majority(test.labels),
            "oracle_accuracy": oracle_accuracy(test), "observable_oracle_accuracy": observable_oracle_accuracy(test),
            "accuracy": _fit_and_score(train, test, seed),
        }
    if folds:
        out["object_folds"] = object_folds(ds, folds, seed)
    return out


def fold_of_objects(objects: np.ndarray, k: int, seed: int) -> dict[str, int]:
    """Object name → fold in 0..k-1: the sorted distinct names permuted with `seed`, dealt round-robin (fold
    sizes differ by at most one object)."""
    names = np.array(sorted({str(o) for o in objects}))
    if not 2 <= k <= len(names):
        raise ValueError(f"object folds: k must be in 2..{len(names)} (the dataset's objects), not {k}")
    order = np.random.default_rng(seed).permutation(len(names))
    return {str(names[j]): i % k for i, j in enumerate(order)}


def _folds(ds: Dataset, k: int, seed: int) -> tuple[dict[str, int], np.ndarray]:
    """(object → fold, each window's fold)."""
    if "object" not in ds.meta:
        raise ValueError(f"{ds.root}: object folds need the windows' `object` column")
    fold_of = fold_of_objects(ds.meta["object"], k, seed)
    return fold_of, np.array([fold_of[str(o)] for o in ds.meta["object"]])


def object_folds(ds: Dataset, k: int = OBJECT_FOLDS, seed: int = 0) -> dict:
    """Leave-objects-out cross-validation of every probe: per fold, fitted on the other folds' windows and scored
    on the fold's (every window is scored once). Pooled accuracy over all windows, its standard deviation over
    folds, per fold the `all` probes' gap to the observable oracle on the fold's windows, and both oracles."""
    fold_of, fold = _folds(ds, k, seed)
    per_fold = []
    for f in range(k):
        train, test = ds.select(fold != f), ds.select(fold == f)
        obs = observable_oracle_accuracy(test)
        acc = _fit_and_score(train, test, seed)
        # The baseline a probe has to beat: the training folds' majority class, called on every test window.
        train_says = float(train.labels.mean() >= 0.5)
        per_fold.append({
            "objects": sorted(o for o, i in fold_of.items() if i == f), "n": len(test),
            "majority": float(np.mean(test.labels == train_says)), "oracle_accuracy": oracle_accuracy(test),
            "observable_oracle_accuracy": obs, "accuracy": acc,
        })
    n = np.array([r["n"] for r in per_fold], float)

    def pooled(get) -> float:
        return float(np.dot([get(r) for r in per_fold], n) / n.sum())

    groups = per_fold[0]["accuracy"]
    accuracy = {g: {m: {"pooled": pooled(lambda r, g=g, m=m: r["accuracy"][g][m]),
                        "fold_sd": float(np.std([r["accuracy"][g][m] for r in per_fold], ddof=1))}
                    for m in groups[g]} for g in groups}
    gaps = {m: [r["accuracy"]["all"][m] - r["observable_oracle_accuracy"] for r in per_fold
                if r["observable_oracle_accuracy"] is not None] for m in groups["all"]}
    return {
        "k": k, "seed": seed, "n": int(n.sum()), "folds": per_fold, "accuracy": accuracy,
        # Every window lies in exactly one fold: the oracles pooled over folds are the oracles on the whole dataset.
        "majority": pooled(lambda r: r["majority"]), "oracle_accuracy": oracle_accuracy(ds),
        "observable_oracle_accuracy": observable_oracle_accuracy(ds),
        "all_minus_observable_oracle": {m: {"mean": float(np.mean(g)), "min": float(np.min(g)), "max": float(np.max(g))}
                                        for m, g in gaps.items() if g},
    }


def fold_features(ds: Dataset, k: int = OBJECT_FOLDS, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per object fold of `object_folds`: (its windows' mask, the `all` features of the other folds' windows and
    of its own, PCA fitted on the other folds'). Computed once for `learning_curve` and `with_hidden`."""
    _, fold = _folds(ds, k, seed)
    out = []
    for f in range(k):
        tr, te = features(ds.select(fold != f), ds.select(fold == f))
        mods = [m for m in MODALITIES if m in tr]
        out.append((fold == f, np.concatenate([tr[c] for c in mods], axis=1), np.concatenate([te[c] for c in mods], axis=1)))
    return out


def _hits(xtr: np.ndarray, ytr: np.ndarray, xte: np.ndarray, yte: np.ndarray, seed: int) -> dict[str, int]:
    """Test windows each probe gets right; a training part of one class (a small share of a small dataset) calls
    that class everywhere, as any probe fitted on it would."""
    if len(np.unique(ytr)) < 2:
        return {name: int(np.sum(yte == ytr[0])) for name in _models(seed)}
    return {name: int(np.sum(make().fit(xtr, ytr).predict(xte) == yte)) for name, make in _models(seed).items()}


def learning_curve(ds: Dataset, fractions=(0.25, 0.5, 1.0), k: int = OBJECT_FOLDS, seed: int = 0,
                   folds: list | None = None, by: str = "episodes") -> dict:
    """Would more labelled data of the same simulator help? The `all` probes of `object_folds`, each fold's
    probes fitted on a share of its training folds' episodes (`by="episodes"`) or of their objects (`by="objects"`,
    every episode of the objects kept; at least one object) — drawn with `seed`, nested: a smaller share's are
    among a larger's — and scored on the whole fold; pooled accuracy per share. The features (PCA too) are those
    of every training window (`fold_features`, or `folds` when given): the share is of the labels.
    A curve still rising at 1 says the probes are short of data; a flat one, that the features lack the
    information (more episodes would not close a gap to the oracle). The objects' curve against the episodes'
    at the same training windows: steeper says the probes are short of objects (of the variety between them),
    not of episodes of the objects they have."""
    if by not in ("episodes", "objects"):
        raise ValueError(f"learning curve: by must be episodes or objects, not {by!r}")
    fractions = sorted({float(f) for f in fractions})
    if not fractions or not 0.0 < fractions[0] or fractions[-1] > 1.0:
        raise ValueError(f"learning curve: fractions must lie in (0, 1], not {fractions}")
    folds = fold_features(ds, k, seed) if folds is None else folds
    if by == "objects":
        unit = np.asarray(ds.meta["object"], dtype=object)
    else:
        unit = np.array([f"{r}/{int(e)}" for r, e in zip(ds.meta["robot"], ds.meta["episode"])], dtype=object)
    y = ds.labels.astype(int)
    rng = np.random.default_rng(seed)
    rows = {f: {"n_train": 0, "n_units": 0, "hits": {}} for f in fractions}
    for te, xtr, xte in folds:
        units = unit[~te]
        distinct = np.unique(units)
        order = distinct[rng.permutation(len(distinct))]
        for frac in fractions:
            kept = order[: max(1, int(round(frac * len(distinct))))]
            keep = np.isin(units, kept)
            for name, h in _hits(xtr[keep], y[~te][keep], xte, y[te], seed).items():
                rows[frac]["hits"][name] = rows[frac]["hits"].get(name, 0) + h
            rows[frac]["n_train"] += int(keep.sum())
            rows[frac]["n_units"] += len(kept)
    n = len(ds)
    return {"k": k, "seed": seed, "n": n, "by": by, "observable_oracle_accuracy": observable_oracle_accuracy(ds),
            "curve": [{"fraction": frac, "mean_train_windows": r["n_train"] / len(folds),
                       f"mean_train_{by}": r["n_units"] / len(folds),
                       "accuracy": {m: h / n for m, h in r["hits"].items()}} for frac, r in rows.items()]}


def with_hidden(ds: Dataset, hidden: dict[str, np.ndarray], sets: dict[str, list[str]], k: int = OBJECT_FOLDS,
                seed: int = 0, folds: list | None = None) -> dict:
    """Where is the gap to the oracle? The `all` probes of `object_folds`, then the same with simulator truths no
    sensor reads exactly appended to the features (`hidden`: name → one value, or a row of values, per window,
    e.g. calibrate's `lever_arm_m`): for each named set of them, pooled accuracy over the folds. A truth whose addition closes most
    of the gap is one the sensors (or these features) do not show well enough."""
    unknown = sorted({c for cols in sets.values() for c in cols} - set(hidden))
    if unknown:
        raise ValueError(f"with_hidden: no values for {', '.join(unknown)}")
    folds = fold_features(ds, k, seed) if folds is None else folds
    y = ds.labels.astype(int)
    sets = {"all": [], **sets}
    hits = {s: {} for s in sets}
    for te, xtr0, xte0 in folds:
        for s, cols in sets.items():
            extra = [np.asarray(hidden[c], float).reshape(len(te), -1) for c in cols]
            xtr = np.concatenate([xtr0, *(x[~te] for x in extra)], axis=1)
            xte = np.concatenate([xte0, *(x[te] for x in extra)], axis=1)
            for name, h in _hits(xtr, y[~te], xte, y[te], seed).items():
                hits[s][name] = hits[s].get(name, 0) + h
    n = len(ds)
    return {"k": k, "seed": seed, "n": n, "observable_oracle_accuracy": observable_oracle_accuracy(ds),
            "oracle_accuracy": oracle_accuracy(ds),
            "sets": [{"set": s, "added": sets[s], "accuracy": {m: h / n for m, h in hits[s].items()}} for s in sets]}


def markdown(result: dict) -> str:
    lines = ["| modality | " + " | ".join(f"{r}: logistic | {r}: boosted" for r in result["splits"]) + " |",
             "|---|" + "---:|---:|" * len(result["splits"])]
    first = next(iter(result["splits"].values()))
    for group in first["accuracy"]:
        cells = []
        for r in result["splits"].values():
            a = r["accuracy"][group]
            cells += [f"{100 * a['logistic']:.1f} %", f"{100 * a['boosted']:.1f} %"]
        lines.append(f"| {group} | " + " | ".join(cells) + " |")
    for key, label in (("majority", "majority class"), ("observable_oracle_accuracy", "observable oracle"),
                       ("oracle_accuracy", "full-information oracle")):
        cells = []
        for r in result["splits"].values():
            v = r[key]
            cells += ["—" if v is None else f"{100 * v:.1f} %"] * 2
        lines.append(f"| *{label}* | " + " | ".join(cells) + " |")
    ns = ", ".join(f"{rule}: {r['n_train']} train+val / {r['n_test']} test windows" for rule, r in result["splits"].items())
    text = "\n".join(lines) + f"\n\nDecision windows ({ns}).\n"
    if "object_folds" in result:
        text += "\n" + folds_markdown(result["object_folds"])
    return text


def _pct(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.1f} %"


def folds_markdown(cv: dict) -> str:
    """The leave-objects-out cross-validation's table: pooled accuracy ± the standard deviation over folds."""
    k = cv["k"]
    lines = [f"## Leave-objects-out, {k} folds of the objects",
             "",
             f"Each object's windows scored once, by probes fitted on the other {k - 1} folds' objects; accuracy pooled "
             f"over the {cv['n']} decision windows, ± the standard deviation over the {k} folds.",
             "",
             "| modality | logistic | boosted |",
             "|---|---:|---:|"]
    for group, a in cv["accuracy"].items():
        lines.append(f"| {group} | " + " | ".join(f"{100 * a[m]['pooled']:.1f} ± {100 * a[m]['fold_sd']:.1f} %"
                                                  for m in ("logistic", "boosted")) + " |")
    for key, label in (("majority", "training folds' majority class"), ("observable_oracle_accuracy", "observable oracle"),
                       ("oracle_accuracy", "full-information oracle")):
        lines.append(f"| *{label}* | {_pct(cv[key])} | {_pct(cv[key])} |")
    gap = cv.get("all_minus_observable_oracle", {})
    if gap:
        lines += ["", "`all` minus the observable oracle on each fold's windows, points: " + "; ".join(
            f"{m} {100 * g['mean']:+.1f} (folds {100 * g['min']:+.1f} to {100 * g['max']:+.1f})" for m, g in gap.items()) + "."]
    lines += ["", "| fold | objects | windows | training folds' majority | observable oracle | all: boosted |", "|---:|---|---:|---:|---:|---:|"]
    for i, r in enumerate(cv["folds"]):
        lines.append(f"| {i} | {', '.join(r['objects'])} | {r['n']} | {_pct(r['majority'])} | "
                     f"{_pct(r['observable_oracle_accuracy'])} | {_pct(r['accuracy']['all']['boosted'])} |")
    return "\n".join(lines) + "\n"


def write(result: dict, out: Path, command: str = "") -> None:
    """`out/probe.json` and `out/PROBE.md` (the table, the dataset it came from and the command that reruns it)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "probe.json").write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    head = "# Per-modality probes\n\n"
    if result.get("dataset_hash"):
        head += f"Dataset `{result['dataset']}` (sha256 `{result['dataset_hash']}`), seed {result.get('seed', 0)}.\n\n"
    tail = f"\nRerun:\n\n```sh\n{command}\n```\n" if command else ""
    (out / "PROBE.md").write_text(head + markdown(result) + tail)
