"""`temu-models crossval`: a run config's leave-objects-out accuracy over every object, not over 4.

    temu-models crossval --dataset D --config run.json --out OUT [--folds 6] [--seed 0] [--no-val]

The dataset's objects split holds out 4 of the 26 objects for test (and 4 for val), so a model's score on it
says as much about those 4 objects as about unseen objects: over the probes' 6 object folds
(`probe.fold_of_objects`, the same deal for the same seed) the gap to the observable oracle runs from 7.3 points
under to 0.4 over on the default dataset. Here the config is trained once per fold: fold f's objects are the
test part, fold f + 1's (mod k) the val part (model selection, as in `train`), the other k − 2 folds train;
`ft` / `proprio` are standardised with the training part's statistics (mean and standard deviation per channel
over the present timesteps of its decision windows, a constant channel keeping std 1, as `temu dataset build`
computes its specs' — from the windows the run trains on, so no val or test value enters), installed as the
fold dataset's `objects` rule. The config's `train.split` must be `objects`.

`--no-val` (`val=False`): no val part — fold f's objects are the test part and every other fold trains (k − 1
folds, a quarter more objects at k = 6), for exactly the config's `train.iterations`, the last state kept (`train`
without a val part); the fold's result has no val scores and best iteration −1. This measures what selection on
4–5 val objects costs against what more training objects bring; the iteration count is the config's, chosen
before any fold is scored.

`OUT/fold-<f>/` holds each fold's run (`checkpoint.pt`, `history.json`, `result.json`); a rerun into the same
folder reuses every fold finished for this dataset and config and continues an unfinished one from its last
checkpoint, like the report. `OUT/crossval.json` and `OUT/CROSSVAL.md`: per fold the objects, the val and test
scores and both oracles on the test windows; pooled over all windows (each is a test window exactly once) the
accuracy, its standard deviation over folds, the observable oracle and the per-fold gap to it; for a model of
several modalities also the hide-one and hide-all-but-one ablations (R3 Tables 3–4, `analysis.ablations`: a
hidden modality replaced by its training part's mean) on each fold's test windows, pooled — the hide-one ranking
over every object rather than over 4. A finished fold whose result predates the ablations gets them from its
checkpoint.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .config import ConfigError, RunConfig
from .data import Dataset, DatasetError
from .metrics import evaluate, observable_oracle_accuracy, oracle_accuracy, predict

NUMERIC = ("ft", "proprio")
PREDICTIONS = "predictions.csv"
PREDICTION_COLUMNS = ("window", "robot", "episode", "object", "label", "logit", "predicted", "oracle_p_unstable",
                      "observable_oracle_p_unstable")
SURE = 0.4  # `error_analysis`: the observable oracle is sure of a window where |P(unstable) − 0.5| > SURE


def fold_parts(fold: np.ndarray, f: int, k: int, val: bool = True) -> np.ndarray:
    """Each window's part for fold `f` of `k`: test = fold f, val = fold (f + 1) mod k (none when not `val`),
    train = the rest."""
    held = val & (fold == (f + 1) % k)
    return np.where(fold == f, "test", np.where(held, "val", "train"))


def _stats(raw: np.ndarray, mask: np.ndarray) -> tuple[list[float], list[float]]:
    """Per-channel mean and standard deviation over the present timesteps (float64 sums, a constant channel
    keeping std 1), as the dataset builder's normalisation pass."""
    present = mask > 0
    v = raw[present].reshape(-1, raw.shape[-1]).astype(np.float64)
    if len(v) < 2:
        return [0.0] * raw.shape[-1], [1.0] * raw.shape[-1]
    mean = v.mean(axis=0)
    std = np.sqrt(np.maximum((v * v).mean(axis=0) - mean * mean, 0.0))
    std = np.where(std > 1e-6, std, 1.0)
    return [float(np.float32(x)) for x in mean], [float(np.float32(x)) for x in std]


def fold_dataset(ds: Dataset, fold: np.ndarray, f: int, k: int, val: bool = True) -> Dataset:
    """The dataset with fold `f`'s parts (`fold_parts`) as its `objects` rule and `ft` / `proprio` standardised with the
    statistics of that rule's training windows (the spec's normalisation replaced: the checkpoint records it)."""
    if not ds.raw:
        raise DatasetError(f"{ds.root}: cross-validation needs the frames layout's raw ft / proprio values "
                           "(dataset version 2: rebuild it with `temu dataset build`)")
    parts = fold_parts(fold, f, k, val)
    train = parts == "train"
    norm = dict(ds.spec.get("normalization") or {})
    for name in NUMERIC:
        if name in ds.raw:
            norm[f"{name}_mean"], norm[f"{name}_std"] = _stats(ds.raw[name][train], ds.masks[name][train])
    spec = {**ds.spec, "normalization": norm}
    spec_id = f"objects-fold-{f}-of-{k}" + ("" if val else "-no-val")
    info = {**ds.info, "spec_id": spec_id, "split_specs": {"objects": spec_id}}
    base = Dataset(root=ds.root, spec=spec, info=info, inputs=ds.inputs,
                   masks=ds.masks, labels=ds.labels, splits={**ds.splits, "objects": parts}, meta=ds.meta, hash=ds.hash,
                   raw=ds.raw, split_specs={"objects": spec}, normalized_for=None, pre_decision_ns=ds.pre_decision_ns)
    return base.for_split("objects")


def unseen_object_oracle(ds: Dataset, path: str | Path) -> np.ndarray:
    """Each window's observable oracle *of an unseen object* (P(unstable) with each rollout's friction drawn from
    another object's prior; `physics::unseen_object_oracle`) from the CSV that the simulator's `calibrate` example
    writes for the archive's seed and robot (`cargo run --release -p temu-sim --example calibrate -- EPISODES
    CONFIG OUT.csv --seed S`). Rows are matched as `calibrate_columns` says."""
    return calibrate_columns(ds, path, ("unseen_object_oracle",), flag="--unseen-oracle")["unseen_object_oracle"]


def read_calibrate_csv(path: str | Path, need: set[str] | tuple[str, ...], flag: str = "--calibrate-csv"
                       ) -> dict[tuple[str, int], dict[str, str]]:
    """The simulator's `calibrate` CSV (one row per episode: its hidden physics and oracles), keyed as datasets
    and predictions name an episode: (`r<robot>`, episode). A DatasetError, led by `flag`, for a missing file, a
    CSV without the columns `need` (and `robot`, `episode`) or a malformed robot or episode."""
    import csv

    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as e:
        raise DatasetError(f"{flag}: {path}: {e.strerror}") from None
    need = {"robot", "episode", *need}
    if not rows or not need <= set(rows[0]):
        raise DatasetError(f"{flag}: {path}: not calibrate's CSV (needs the columns "
                           f"{', '.join(sorted(need))}; write it with `calibrate ... OUT.csv --seed S`)")
    try:
        return {(f"r{int(r['robot'])}", int(r["episode"])): r for r in rows}
    except ValueError as e:
        raise DatasetError(f"{flag}: {path}: a malformed row ({e})") from None


def calibrate_columns(ds: Dataset, path: str | Path, columns: tuple[str, ...], flag: str = "--calibrate-csv"
                      ) -> dict[str, np.ndarray]:
    """Each window's values of the numeric `columns` of the simulator's `calibrate` CSV (its episodes' hidden
    physics and oracles: `mass_kg`, `lever_arm_m`, `friction`, `actual_force_n`, `unseen_object_oracle`, …). Rows
    are matched by robot (`r<robot>`) and episode (`read_calibrate_csv`); every window needs its row, and each
    row's full-information oracle must equal the dataset's (the same episodes, the same physics) — else a
    DatasetError, led by `flag`, says what differs."""
    rows = read_calibrate_csv(path, {"oracle", *columns}, flag)
    try:
        by = {k: (float(r["oracle"]), [float(r[c]) for c in columns]) for k, r in rows.items()}
    except ValueError as e:
        raise DatasetError(f"{flag}: {path}: a malformed row ({e})") from None
    robots, episodes = ds.meta["robot"], ds.meta["episode"]
    full = ds.meta.get("oracle_p_unstable")
    out = np.empty((len(ds), len(columns)), np.float64)
    missing, differ = [], []
    for i, key in enumerate(zip(robots, (int(e) for e in episodes))):
        row = by.get(key)
        if row is None:
            missing.append(key)
            continue
        if full is not None and full[i] is not None and abs(float(full[i]) - row[0]) > 1e-6:
            differ.append((key, float(full[i]), row[0]))
        out[i] = row[1]
    if differ:
        (r, e), want, got = differ[0]
        raise DatasetError(f"{flag}: {path} is of other episodes: {len(differ)} rows' full-information "
                           f"oracle differs from the dataset's (first: robot {r} episode {e}: {got} against "
                           f"{want}); write it with the archive's seed and simulator config")
    if missing:
        raise DatasetError(f"{flag}: {path} has no row for {len(missing)} of the {len(ds)} windows' episodes "
                           f"(first: robot {missing[0][0]} episode {missing[0][1]}): simulate as many episodes of "
                           "every robot")
    return {c: out[:, j] for j, c in enumerate(columns)}


def _summary(res: dict) -> dict:
    return {k: res[k] for k in ("n", "loss", "accuracy", "precision", "recall", "f1", "tp", "fp", "tn", "fn")}


def crossval(ds: Dataset, cfg: RunConfig, out: str | Path, k: int = 6, seed: int = 0, progress: bool = False,
             build_model=None, command: str = "", unseen_oracle: np.ndarray | None = None, val: bool = True) -> dict:
    """Trains `cfg` on each of `k` object folds of `ds` (decision windows; `data.load_for` for pre-decision
    rows), scores each on its fold's test objects, writes `out/crossval.json` and `out/CROSSVAL.md` (ending with
    `command`, the one that reruns it, when given). `val=False`: no val part, every other fold trains for the
    config's iterations (`--no-val`, the module's docstring). `unseen_oracle`: each window's unseen-object oracle
    (`unseen_object_oracle`), scored beside the others per fold and pooled. `build_model`: `train`'s hook (tests)."""
    from .probe import _folds
    from .report import _cached, _resume_point
    from .train import train

    if cfg.train.split != "objects":
        raise ConfigError(f"train.split: cross-validation is over object folds; the config says {cfg.train.split!r}, "
                          "set it to \"objects\"")
    need, parts = (3, "a test fold, a val fold and one to train on") if val else (2, "a test fold and one to train on")
    if k < need:
        raise ConfigError(f"--folds: at least {need} ({parts}), not {k}")
    try:
        fold_of, fold = _folds(ds, k, seed)
        # The rows every score is on (`Dataset.split`: pre-decision rows only train).
        decision = (ds.meta["kind"] == "decision") if ds.pre_decision_ns else np.ones(len(ds), bool)
    except ValueError as err:
        raise ConfigError(f"--folds: {err}") from err
    if unseen_oracle is not None and len(unseen_oracle) != len(ds):
        raise ValueError(f"unseen_oracle: {len(unseen_oracle)} values for {len(ds)} windows")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folds, predictions = [], []
    for f in range(k):
        fds = fold_dataset(ds, fold, f, k, val)
        run_dir = out / f"fold-{f}"
        windows = np.flatnonzero((fold == f) & decision)  # the fold's test windows (`fds.split`'s order)
        objects = sorted(o for o, i in fold_of.items() if i == f)
        val_objects = sorted(o for o, i in fold_of.items() if i == (f + 1) % k) if val else []
        cached = _cached(run_dir, fds, cfg)
        if cached is not None and (cached.get("objects"), cached.get("val_objects")) != (objects, val_objects):
            cached = None  # another deal of the objects (--folds or --seed changed): trained again
        if cached is None:
            t0 = time.time()
            at = _resume_point(run_dir, fds, cfg)
            res = train(fds, cfg, run_dir, progress=progress, resume=at is not None, build_model=build_model)
            held, test = fds.split("objects", "val"), fds.split("objects", "test")
            cached = {
                "fold": f, "objects": objects, "val_objects": val_objects,
                "dataset_hash": ds.hash, "config": asdict(cfg), "best_val_loss": res.best_val,
                "best_iteration": res.best_iteration,
                "val": _summary(evaluate(res.model, held)) if len(held) else None,
                "test": _summary(evaluate(res.model, test)),
                "observable_oracle_accuracy": observable_oracle_accuracy(test), "oracle_accuracy": oracle_accuracy(test),
                "majority": float(np.mean(test.labels == float(fds.split("objects", "train").labels.mean() >= 0.5))),
                "seconds": round(time.time() - t0, 1),
            }
            if len(cfg.model.modalities) > 1:
                cached["ablations"] = _ablations(res.model, fds)
            write_predictions(res.model, fds, windows, run_dir / PREDICTIONS)
            (run_dir / "result.json").write_text(json.dumps(cached, indent=1) + "\n")
        rows = _predictions_of(run_dir / PREDICTIONS, windows)
        no_ablations = len(cfg.model.modalities) > 1 and "ablations" not in cached
        if (rows is None or no_ablations) and (run_dir / "checkpoint.pt").is_file():
            # A finished fold of an older result: what it lacks comes from its checkpoint, without training.
            model = _fold_model(run_dir, fds, cfg, build_model)
            if rows is None:
                write_predictions(model, fds, windows, run_dir / PREDICTIONS)
                rows = _predictions_of(run_dir / PREDICTIONS, windows)
            if no_ablations:
                cached["ablations"] = _ablations(model, fds)
                (run_dir / "result.json").write_text(json.dumps(cached, indent=1) + "\n")
        rows = rows or []
        for r in rows:
            r["fold"] = f
            if unseen_oracle is not None:
                r["unseen_object_oracle_p_unstable"] = float(unseen_oracle[r["window"]])
        predictions.append(rows)
        if unseen_oracle is not None:
            cached = {**cached, "unseen_object_oracle_accuracy": _oracle_hits(unseen_oracle[windows], ds.labels[windows])}
        folds.append(cached)
    result = summarise(folds, ds.select(decision), cfg, k, seed,
                       None if unseen_oracle is None else unseen_oracle[decision], val=val)
    # Pooled only when every fold has its windows' predictions (a fold committed without them and without its
    # checkpoint has none).
    result["errors"] = error_analysis([r for rows in predictions for r in rows]) if all(predictions) else None
    (out / "crossval.json").write_text(json.dumps(result, indent=1) + "\n")
    tail = f"\nRerun (finished folds are reused):\n\n```sh\n{command}\n```\n" if command else ""
    (out / "CROSSVAL.md").write_text(markdown(result) + tail)
    return result


def _ablations(model, fds: Dataset) -> list[dict]:
    """`analysis.ablations` on the fold's test windows, hidden modalities imputed with its training part's means."""
    from .analysis import ablations

    rows = ablations(model, fds.split("objects", "test"), fds.split("objects", "train").means())
    return [{"setting": r["setting"], "accuracy": r["accuracy"], "f1": r["f1"]} for r in rows]


def write_predictions(model, fds: Dataset, windows: np.ndarray, path: Path) -> None:
    """`PREDICTIONS`: one row per test window of the fold (`windows`: their indices in the whole dataset, in the
    test part's order), the logit at full precision and the call `metrics.scores` makes of it (p ≥ 0.5)."""
    import csv

    test = fds.split("objects", "test")
    if len(test) != len(windows):
        raise ValueError(f"{path}: {len(test)} test windows, {len(windows)} indices")
    logits, _ = predict(model, test)
    called = 1.0 / (1.0 + np.exp(-logits)) >= 0.5
    meta = test.meta
    col = lambda name, i: "" if name not in meta or meta[name][i] is None else meta[name][i]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(PREDICTION_COLUMNS)
        for i, win in enumerate(windows):
            w.writerow([int(win), col("robot", i), col("episode", i), col("object", i), int(test.labels[i] >= 0.5),
                        repr(float(logits[i])), int(called[i]), col("oracle_p_unstable", i),
                        col("observable_oracle_p_unstable", i)])
    tmp.replace(path)


def _predictions_of(path: Path, windows: np.ndarray) -> list[dict] | None:
    """The rows of a fold's `PREDICTIONS` when they are of exactly these windows (else None: missing, of another
    deal or another dataset, or not this format)."""
    import csv

    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError:
        return None
    if not rows or tuple(rows[0]) != PREDICTION_COLUMNS or [int(r["window"]) for r in rows] != [int(w) for w in windows]:
        return None
    num = lambda v: None if v == "" else float(v)
    return [{"window": int(r["window"]), "object": r["object"], "label": int(r["label"]), "logit": float(r["logit"]),
             "predicted": int(r["predicted"]), "oracle_p_unstable": num(r["oracle_p_unstable"]),
             "observable_oracle_p_unstable": num(r["observable_oracle_p_unstable"])} for r in rows]


# (the key prefix in `error_analysis`' counts, the rows' column, the name CROSSVAL.md gives it)
ORACLES = (("observable_oracle", "observable_oracle_p_unstable", "observable oracle"),
           ("oracle", "oracle_p_unstable", "full oracle"),
           ("unseen_object_oracle", "unseen_object_oracle_p_unstable", "unseen-object oracle"))


def _calls(rows: list[dict]) -> dict:
    """A set of windows' counts: n, unstable, the model's accuracy, false alarms (stable windows called unstable)
    and misses, and each oracle present on every row the same (`<oracle>_accuracy`, …)."""
    y = np.array([r["label"] for r in rows], bool)
    out = {"n": len(rows), "unstable": int(y.sum())}

    def add(prefix: str, called: np.ndarray) -> None:
        out[f"{prefix}accuracy"] = float(np.mean(called == y)) if len(y) else None
        out[f"{prefix}false_alarms"] = int(np.sum(called & ~y))
        out[f"{prefix}misses"] = int(np.sum(~called & y))

    add("", np.array([r["predicted"] for r in rows], bool))
    for name, column, _ in ORACLES:
        if rows and all(r.get(column) is not None for r in rows):
            add(f"{name}_", np.array([r[column] for r in rows], float) >= 0.5)
    return out


def error_analysis(rows: list[dict]) -> dict:
    """Where a model's errors are, from its test windows' `PREDICTIONS` rows (every fold's, pooled): by class
    (`stable`, `unstable`), on the windows the observable oracle is sure of (`sure`: |P − 0.5| > `SURE`), and by
    object (each with its fold's test fold index when rows carry it), worst first by accuracy minus the
    observable oracle's (the model's accuracy when there is no oracle)."""
    y = np.array([r["label"] for r in rows], bool)
    out = {"stable": _calls([r for r, u in zip(rows, y) if not u]), "unstable": _calls([r for r, u in zip(rows, y) if u])}
    if rows and all(r.get("observable_oracle_p_unstable") is not None for r in rows):
        sure = [r for r in rows if abs(r["observable_oracle_p_unstable"] - 0.5) > SURE]
        out["sure"] = {"threshold": SURE, "share": len(sure) / len(rows), **_calls(sure)}
    objects = {}
    for r in rows:
        objects.setdefault(r["object"], []).append(r)
    by = [{"object": o, **({"fold": rs[0]["fold"]} if "fold" in rs[0] else {}), **_calls(rs)}
          for o, rs in objects.items()]

    def key(b: dict) -> tuple:
        gap = b["accuracy"] - b["observable_oracle_accuracy"] if "observable_oracle_accuracy" in b else b["accuracy"]
        return gap, b["object"]

    out["by_object"] = sorted(by, key=key)
    return out


def _fold_model(run_dir: Path, fds: Dataset, cfg: RunConfig, build_model=None):
    """The fold's best-by-val model from its checkpoint (what `train` returned when it finished)."""
    import torch

    from .models import model_for
    from .train import CHECKPOINT

    ck = torch.load(run_dir / CHECKPOINT, map_location="cpu", weights_only=True)
    model = build_model(cfg.model, fds.info["inputs"]) if build_model else model_for(cfg.model, fds)
    model.load_state_dict(ck["model"])
    return model.eval()


def _oracle_hits(p: np.ndarray, labels: np.ndarray) -> float:
    return float(np.mean((p >= 0.5) == labels.astype(bool)))


def _gaps(folds: list[dict], key: str) -> dict | None:
    gaps = [r["test"]["accuracy"] - r[key] for r in folds if r.get(key) is not None]
    return {"mean": float(np.mean(gaps)), "min": float(np.min(gaps)), "max": float(np.max(gaps))} if gaps else None


def summarise(folds: list[dict], ds: Dataset, cfg: RunConfig, k: int, seed: int,
              unseen_oracle: np.ndarray | None = None, val: bool = True) -> dict:
    n = np.array([r["test"]["n"] for r in folds], float)
    acc = np.array([r["test"]["accuracy"] for r in folds])
    unseen = {}
    if unseen_oracle is not None:
        unseen = {"unseen_object_oracle_accuracy": _oracle_hits(unseen_oracle, ds.labels),
                  "minus_unseen_object_oracle": _gaps(folds, "unseen_object_oracle_accuracy")}
    return {
        "dataset": str(ds.root), "dataset_hash": ds.hash, "config": asdict(cfg), "k": k, "seed": seed, "val": val,
        "n": int(n.sum()),
        "accuracy": float(np.dot(acc, n) / n.sum()), "fold_sd": float(np.std(acc, ddof=1)),
        "majority": float(np.dot([r["majority"] for r in folds], n) / n.sum()),
        # Every window is a test window of exactly one fold: the pooled oracles are the whole dataset's.
        "observable_oracle_accuracy": observable_oracle_accuracy(ds), "oracle_accuracy": oracle_accuracy(ds),
        "minus_observable_oracle": _gaps(folds, "observable_oracle_accuracy"),
        **unseen,
        "ablations": _pooled_ablations(folds, n),
        "folds": folds,
    }


def _pooled_ablations(folds: list[dict], n: np.ndarray) -> dict[str, float] | None:
    """{setting: accuracy pooled over every fold's test windows}; None unless every fold has the ablations."""
    if not folds or not all(f.get("ablations") for f in folds):
        return None
    per = [{r["setting"]: r["accuracy"] for r in f["ablations"]} for f in folds]
    return {s: float(np.dot([p[s] for p in per], n) / n.sum()) for s in per[0] if all(s in p for p in per)}


def _pct(v) -> str:
    return "—" if v is None else f"{100 * v:.1f} %"


def markdown(r: dict) -> str:
    m = r["config"]["model"]
    lines = [
        "# Leave-objects-out cross-validation",
        "",
        f"Dataset `{r['dataset']}` (sha256 `{r['dataset_hash']}`), {r['k']} object folds (seed {r['seed']}); model "
        f"`{m['kind']}` on {', '.join(m['modalities'])}, {r['config']['train']['iterations']} iterations, "
        f"train.seed {r['config']['train']['seed']}"
        + (", **no val part**: every other fold trains and the last iteration's model is scored (`--no-val`)."
           if r.get("val") is False else "."),
        "",
        f"Accuracy pooled over the {r['n']} decision windows (each a test window once): **{_pct(r['accuracy'])}** "
        f"(± {100 * r['fold_sd']:.1f} over folds); observable oracle {_pct(r['observable_oracle_accuracy'])}, "
        f"full-information oracle {_pct(r['oracle_accuracy'])}, the training folds' majority class "
        f"{_pct(r['majority'])}.",
    ]
    g = r.get("minus_observable_oracle")
    if g:
        lines.append(f"Minus the observable oracle on each fold's test windows: {100 * g['mean']:+.1f} points "
                     f"(folds {100 * g['min']:+.1f} to {100 * g['max']:+.1f}).")
    unseen = "unseen_object_oracle_accuracy" in r
    if unseen:
        g = r.get("minus_unseen_object_oracle")
        lines += ["", f"The observable oracle of an unseen object (each rollout's friction drawn from another object's "
                  f"prior: what a model reading every sensor perfectly could do on an object outside its training "
                  f"set; from the simulator's `calibrate` CSV): {_pct(r['unseen_object_oracle_accuracy'])} pooled; "
                  f"minus it on each fold's test windows: {100 * g['mean']:+.1f} points (folds "
                  f"{100 * g['min']:+.1f} to {100 * g['max']:+.1f})."]
    lines += ["", "| fold | test objects | val objects | test n | val accuracy | test accuracy | observable oracle | "
              + ("unseen-object oracle | " if unseen else "") + "best iteration |",
              "|---:|---|---|---:|---:|---:|---:|" + ("---:|" if unseen else "") + "---:|"]
    for f in r["folds"]:
        lines.append(f"| {f['fold']} | {', '.join(f['objects'])} | {', '.join(f['val_objects'])} | {f['test']['n']} | "
                     f"{_pct((f['val'] or {}).get('accuracy'))} | {_pct(f['test']['accuracy'])} | "
                     f"{_pct(f['observable_oracle_accuracy'])} | "
                     + (f"{_pct(f.get('unseen_object_oracle_accuracy'))} | " if unseen else "")
                     + f"{f['best_iteration']} |")
    ab = r.get("ablations")
    if ab:
        lines += ["", "Ablations (R3 Tables 3–4): a hidden modality replaced by its fold's training mean, on every "
                  "fold's test windows, pooled.", "", "| setting | accuracy | minus all |", "|---|---:|---:|"]
        for s, acc in ab.items():
            name = ("all" if s == "all" else f"only {s[5:]}" if s.startswith("only-") else f"all but {s[5:]}")
            drop = "" if s == "all" else f"{100 * (acc - ab['all']):+.1f}"
            lines.append(f"| {name} | {_pct(acc)} | {drop} |")
    if r.get("errors"):
        lines += ["", *_errors_markdown(r["errors"])]
    return "\n".join(lines) + "\n"


def _errors_markdown(e: dict) -> list[str]:
    names = [(n, label) for n, _, label in ORACLES if f"{n}_accuracy" in e["stable"]]

    def against(c: dict, count: str) -> str:
        return "; ".join(f"{label} {_pct(c[f'{n}_accuracy'])} ({c[f'{n}_{count}']})" for n, label in names)

    st, un = e["stable"], e["unstable"]
    lines = ["## Where the errors are", "",
             "From every fold's `fold-<f>/predictions.csv` (its test windows: the model's call at P(unstable) ≥ 0.5 and "
             "both oracles'), pooled.", "",
             f"- Stable windows ({st['n']}): **{_pct(st['accuracy'])}**, {st['false_alarms']} false alarms"
             + (f" — {against(st, 'false_alarms')}" if names else "") + ".",
             f"- Unstable windows ({un['n']}): **{_pct(un['accuracy'])}**, {un['misses']} misses"
             + (f" — {against(un, 'misses')}" if names else "") + "."]
    sure = e.get("sure")
    if sure and not sure["n"]:
        lines.append(f"- The observable oracle is sure of no window (P(unstable) within {0.5 - sure['threshold']:.1f} "
                     "of 0 or 1).")
    elif sure:
        lines.append(f"- The {sure['n']} windows ({_pct(sure['share'])}) the observable oracle is sure of (P(unstable) "
                     f"within {0.5 - sure['threshold']:.1f} of 0 or 1): **{_pct(sure['accuracy'])}** against its "
                     f"{_pct(sure['observable_oracle_accuracy'])}.")
    obs = "observable_oracle_accuracy" in e["stable"]
    lines += ["", "By object, worst first" + (" (accuracy minus the observable oracle's)" if obs else "") + ":", "",
              "| object | fold | n | unstable | accuracy | false alarms | misses |"
              + (" observable oracle | its false alarms | its misses | minus it |" if obs else ""),
              "|---|---:|---:|---:|---:|---:|---:|" + ("---:|---:|---:|---:|" if obs else "")]
    for b in e["by_object"]:
        row = (f"| {b['object']} | {b.get('fold', '—')} | {b['n']} | {b['unstable']} | {_pct(b['accuracy'])} | "
               f"{b['false_alarms']} | {b['misses']} |")
        if obs:
            row += (f" {_pct(b['observable_oracle_accuracy'])} | {b['observable_oracle_false_alarms']} | "
                    f"{b['observable_oracle_misses']} | {100 * (b['accuracy'] - b['observable_oracle_accuracy']):+.1f} |")
        lines.append(row)
    return lines
