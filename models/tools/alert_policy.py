"""Choose the predictive alert policy's defaults (arming phases, threshold, consecutive windows) on validation
episodes.

    python models/tools/alert_policy.py --archive VAL_ARCHIVE --model models/default/temu-default.onnx --out WORK

VAL_ARCHIVE must be episodes no reported figure is computed on: a simulator seed of its own (the shipped defaults
come from `temu sim --robots 8 --episodes 72 --seed 7 --out VAL_ARCHIVE` — 30 episodes per robot were too few to choose from; the
default dataset is seed 0, the live check seed 100).
Every sliding window of the archive is built with the model's spec (`temu model spec`) and scored by ONNX
Runtime, robot by robot (a sliding dataset of 500 episodes does not fit in memory as float32 at once; the scores
are kept in WORK/scores.npz and reused while the model file's bytes and the dataset are the same); the service's
policy is replayed per episode in window-end order — a window is armed when the episode is in one of
`arm_phases` at its end (robots with episode events), or, for robots without events, whenever it found its
pre-contact reference (`arm_without_events`); `consecutive` armed windows with p ≥ `threshold` fire — and an
episode counts as alerted when the policy fires at least once (hysteresis and cooldown decide how often, not
whether). Prints the counts of stable and unstable episodes alerted for each (arming, threshold, consecutive)
within twice the false-alarm limit, and two choices — for robots with events (`[alert]`) and for robots
without (`[alert_without_events]`): the most unstable episodes alerted with at most `--max-false` (10 %) of the
stable ones. The without-events replay is per episode, on the dataset's sliding windows (each inside one
episode); live, such a robot is one stream — its state is not reset at each episode and windows between
episodes are armed too — so its figures are a lower bound on its false alarms. Per window position it also prints how well p separates the episodes (AUC), which is what decides
the arming phases: the shipped model sees decision windows in training (ending at the start of the shake), its
p separates well in `pose` and not once the shake is in its window.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pyarrow.parquet as pq  # noqa: E402
from model_scoring import check_built_from, model_dataset, onnx_p  # noqa: E402
from temu_models import data  # noqa: E402

ARM_SETS = (("pose",), ("pose", "stability"))
COLUMNS = ("p", "robot", "episode", "end_ns", "phase", "reference_found", "label")


def _file_sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def window_scores(archive: Path, model: Path, work: Path, temu: str) -> dict[str, np.ndarray]:
    """Every sliding window's p and what the policy needs of it (robot, episode, end, phase, reference found,
    label), scored robot by robot; kept in `work/scores.npz`, reused while the model file's bytes and the dataset
    are the ones it was scored from (a model retrained in place is scored again)."""
    cache = work / "scores.npz"
    ds_dir = work / "dataset"
    model_sha = _file_sha256(model)
    if cache.is_file() and (ds_dir / "dataset.json").is_file():
        check_built_from(ds_dir, archive)
        z = dict(np.load(cache, allow_pickle=False))
        if (set(COLUMNS) <= set(z) and str(z.get("model_sha256")) == model_sha
                and str(z.get("dataset_hash")) == data.dataset_hash(ds_dir)):
            return z
    model_dataset(archive, model, work, temu, sliding=True, load=False)
    robots = sorted(set(pq.read_table(sorted((ds_dir / "windows").glob("part-*.parquet")), columns=["robot"])["robot"].to_pylist()))
    cols: dict[str, list] = {c: [] for c in COLUMNS}
    for r in robots:
        ds = data.load(ds_dir, kinds=("sliding",), with_hash=False, robots=(r,))
        if "reference_found" not in ds.meta:
            raise SystemExit(f"{ds_dir}: built before windows carried `reference_found`: remove it and run again")
        cols["p"].append(onnx_p(model, ds))
        cols["robot"].append(ds.meta["robot"].astype(str))
        cols["episode"].append(ds.meta["episode"].astype(np.int64))
        cols["end_ns"].append(ds.meta["end_ns"].astype(np.int64))
        cols["phase"].append(ds.meta["phase"].astype(str))
        cols["reference_found"].append(ds.meta["reference_found"].astype(bool))
        cols["label"].append(ds.labels)
        del ds
    z = {c: np.concatenate(v) for c, v in cols.items()}
    z["model_sha256"] = np.array(model_sha)
    z["dataset_hash"] = np.array(data.dataset_hash(ds_dir))
    np.savez(cache, **z)
    return z


def episodes(z: dict[str, np.ndarray]) -> list[tuple[bool, np.ndarray, np.ndarray, np.ndarray]]:
    """Per labelled episode: (unstable, p, the phase at each window's end, whether each window found its
    reference), in window-end order."""
    key = np.char.add(np.char.add(z["robot"].astype(str), "/"), z["episode"].astype(str))
    order = np.lexsort((z["end_ns"], key))
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    out = []
    for a, b in zip(starts, np.r_[starts[1:], len(key)]):
        rows = order[a:b]
        out.append((bool(z["label"][rows[0]]), z["p"][rows], z["phase"][rows].astype(str),
                    z["reference_found"][rows].astype(bool)))
    return out


def separation(eps, min_n: int = 10) -> list[dict]:
    """Per window position relative to the episode's first sliding window ending in `stability` (the first after
    its decision point; -1 is the last before it): the AUC of p
    between unstable and stable episodes, and the share of unstable ones above the stable ones' 90th percentile."""
    by: dict[int, tuple[list, list]] = {}
    for u, p, ph, _ in eps:
        first = np.flatnonzero(ph == "stability")
        if len(first) == 0:
            continue
        for i in np.flatnonzero(np.isin(ph, ("pose", "stability"))):
            by.setdefault(int(i - first[0]), ([], []))[0 if u else 1].append(float(p[i]))
    rows = []
    for d in sorted(by):
        un, st = (np.asarray(v) for v in by[d])
        if len(un) < min_n or len(st) < min_n:
            continue
        auc = float(np.mean(un[:, None] > st[None, :]) + 0.5 * np.mean(un[:, None] == st[None, :]))
        rows.append({"position": d, "unstable": len(un), "stable": len(st), "auc": round(auc, 3),
                     "unstable_over_stable_p90": round(float(np.mean(un > np.quantile(st, 0.9))), 3)})
    return rows


def fires(p: np.ndarray, armed: np.ndarray, threshold: float, consecutive: int) -> bool:
    streak = 0
    for q, a in zip(p, armed):
        streak = streak + 1 if a and q >= threshold else 0
        if streak >= consecutive:
            return True
    return False


def sweep(eps, thresholds, counts, arm_sets=ARM_SETS, without_events: bool = True) -> list[dict]:
    """One row per (arming, threshold, consecutive): `arming` "events" (armed in `arm_phases`) for each of
    `arm_sets`, and "reference" (a robot without events: armed wherever the window found its reference)."""
    rows = []
    n_st = sum(not e[0] for e in eps)
    n_un = sum(e[0] for e in eps)
    armings = [("events", list(arm), [(u, p, np.isin(ph, arm)) for u, p, ph, _ in eps]) for arm in arm_sets]
    if without_events:
        armings.append(("reference", [], [(u, p, ref) for u, p, _, ref in eps]))
    for arming, phases, armed in armings:
        for t in thresholds:
            for k in counts:
                st = sum(fires(p, a, t, k) for u, p, a in armed if not u)
                un = sum(fires(p, a, t, k) for u, p, a in armed if u)
                rows.append({"arming": arming, "arm_phases": phases, "threshold": round(float(t), 3),
                             "consecutive": k, "stable_alerted": st, "stable": n_st, "unstable_alerted": un,
                             "unstable": n_un})
    return rows


def choose(rows, max_false: float, arming: str = "events") -> dict | None:
    """Of the rows of `arming`: the most unstable episodes alerted with at most `max_false` of the stable ones;
    ties: fewer stable ones alerted, then fewer arming phases, fewer windows, a lower threshold."""
    ok = [r for r in rows if r["arming"] == arming and r["stable_alerted"] <= max_false * r["stable"]]
    if not ok:
        return None
    return max(ok, key=lambda r: (r["unstable_alerted"], -r["stable_alerted"], -len(r["arm_phases"]),
                                  -r["consecutive"], -r["threshold"]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--archive", required=True, type=Path)
    ap.add_argument("--model", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--temu", default=os.environ.get("TEMU_BIN", "temu"))
    ap.add_argument("--max-false", type=float, default=0.10)
    a = ap.parse_args(argv)
    eps = episodes(window_scores(a.archive, a.model, a.out, a.temu))
    rows = sweep(eps, np.round(np.arange(0.1, 0.96, 0.025), 3), range(1, 7))
    best = choose(rows, a.max_false)
    bare = choose(rows, a.max_false, arming="reference")
    sep = separation(eps)
    result = {"archive": str(a.archive), "model": str(a.model), "max_false": a.max_false, "rows": rows, "choice": best,
              "choice_without_events": bare, "separation": sep}
    (a.out / "alert_policy.json").write_text(json.dumps(result, indent=2) + "\n")
    print("| window (0 = first stability window) | AUC | unstable over the stable p90 |\n|---:|---:|---:|")
    for r in sep:
        print(f"| {r['position']:+d} | {r['auc']:.3f} | {r['unstable_over_stable_p90']:.3f} |")
    print("\n| armed | threshold | consecutive | stable alerted | unstable alerted |\n|---|---:|---:|---:|---:|")
    for r in rows:
        if r["stable_alerted"] <= 2 * a.max_false * r["stable"]:
            armed = ", ".join(r["arm_phases"]) if r["arming"] == "events" else "without events (reference found)"
            print(f"| {armed} | {r['threshold']:.3f} | {r['consecutive']} | "
                  f"{r['stable_alerted']} / {r['stable']} | {r['unstable_alerted']} / {r['unstable']} |")
    print(f"\nchoice (≤ {100 * a.max_false:.0f} % of stable episodes alerted): {best}")
    print(f"choice for robots without episode events ([alert_without_events]): {bare}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
