"""Choose the predictive alert policy's defaults (threshold, consecutive windows) on validation episodes.

    python models/tools/alert_policy.py --archive VAL_ARCHIVE --model models/default/temu-default.onnx --out WORK

VAL_ARCHIVE must be episodes no test or report scores: a simulator seed of its own (the shipped defaults come
from `temu sim --robots 4 --episodes 72 --seed 7` — 30 episodes per robot were too few to choose from; the default dataset is seed 0, the live check seed 100).
Every sliding window of the archive is built with the model's spec (`temu model spec`) and scored by ONNX
Runtime, robot by robot (a sliding dataset of 500 episodes does not fit in memory as float32 at once; the scores
are kept in WORK/scores.npz and reused); the service's policy is replayed per episode in window-end order — a
window is armed when the episode is in one of `arm_phases` at its end; `consecutive` armed windows with
p ≥ `threshold` fire — and an episode counts as alerted when the policy fires at least once (hysteresis and
cooldown decide how often, not whether). Prints, for each (arm_phases, threshold, consecutive), the share of
stable and of unstable episodes alerted, and the choice: the most unstable episodes alerted with at most
`--max-false` (10 %) of the stable ones. Per armed window position it also prints how well p separates the
episodes (AUC), which is what decides the arming phases: the shipped model sees decision windows in training
(ending at the start of the shake), its p separates well in `pose` and not once the shake is in its window.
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
from model_scoring import model_dataset, onnx_p  # noqa: E402
from temu_models import data  # noqa: E402

ARM_SETS = (("pose",), ("pose", "stability"))


def window_scores(archive: Path, model: Path, work: Path, temu: str) -> dict[str, np.ndarray]:
    """Every sliding window's p and what the policy needs of it (robot, episode, end, phase, label), scored robot
    by robot; kept in `work/scores.npz` (reused when the model and dataset are the same)."""
    cache = work / "scores.npz"
    ds_dir = work / "dataset"
    if cache.is_file():
        z = dict(np.load(cache, allow_pickle=False))
        if str(z["model"]) == str(model) and str(z["dataset_hash"]) == data.dataset_hash(ds_dir):
            return z
    model_dataset(archive, model, work, temu, sliding=True, load=False)
    robots = sorted(set(pq.read_table(sorted((ds_dir / "windows").glob("part-*.parquet")), columns=["robot"])["robot"].to_pylist()))
    cols: dict[str, list] = {c: [] for c in ("p", "robot", "episode", "end_ns", "phase", "label")}
    for r in robots:
        ds = data.load(ds_dir, kinds=("sliding",), with_hash=False, robots=(r,))
        cols["p"].append(onnx_p(model, ds))
        cols["robot"].append(ds.meta["robot"].astype(str))
        cols["episode"].append(ds.meta["episode"].astype(np.int64))
        cols["end_ns"].append(ds.meta["end_ns"].astype(np.int64))
        cols["phase"].append(ds.meta["phase"].astype(str))
        cols["label"].append(ds.labels)
        del ds
    z = {c: np.concatenate(v) for c, v in cols.items()}
    z["model"] = np.array(str(model))
    z["dataset_hash"] = np.array(data.dataset_hash(ds_dir))
    np.savez(cache, **z)
    return z


def episodes(z: dict[str, np.ndarray]) -> list[tuple[bool, np.ndarray, np.ndarray]]:
    """Per labelled episode: (unstable, p in end order, phase at the window's end in end order)."""
    key = np.char.add(np.char.add(z["robot"].astype(str), "/"), z["episode"].astype(str))
    out = []
    order = np.lexsort((z["end_ns"], key))
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(key)]):
        rows = order[a:b]
        out.append((bool(z["label"][rows[0]]), z["p"][rows], z["phase"][rows].astype(str)))
    return out


def separation(eps, min_n: int = 10) -> list[dict]:
    """Per window position relative to the episode's first `stability` window (its decision point): the AUC of p
    between unstable and stable episodes, and the share of unstable ones above the stable ones' 90th percentile."""
    by: dict[int, tuple[list, list]] = {}
    for u, p, ph in eps:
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


def sweep(eps, thresholds, counts, arm_sets=ARM_SETS) -> list[dict]:
    rows = []
    n_st = sum(not u for u, _, _ in eps)
    n_un = sum(u for u, _, _ in eps)
    for arm in arm_sets:
        armed = [(u, p, np.isin(ph, arm)) for u, p, ph in eps]
        for t in thresholds:
            for k in counts:
                st = sum(fires(p, a, t, k) for u, p, a in armed if not u)
                un = sum(fires(p, a, t, k) for u, p, a in armed if u)
                rows.append({"arm_phases": list(arm), "threshold": round(float(t), 3), "consecutive": k,
                             "stable_alerted": st, "stable": n_st, "unstable_alerted": un, "unstable": n_un})
    return rows


def choose(rows, max_false: float) -> dict | None:
    """The most unstable episodes alerted with at most `max_false` of the stable ones; ties: fewer stable ones
    alerted, then fewer windows, a lower threshold, fewer arming phases."""
    ok = [r for r in rows if r["stable_alerted"] <= max_false * r["stable"]]
    if not ok:
        return None
    return max(ok, key=lambda r: (r["unstable_alerted"], -r["stable_alerted"], -r["consecutive"], -r["threshold"],
                                  -len(r["arm_phases"])))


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
    sep = separation(eps)
    result = {"archive": str(a.archive), "model": str(a.model), "max_false": a.max_false, "rows": rows, "choice": best,
              "separation": sep}
    (a.out / "alert_policy.json").write_text(json.dumps(result, indent=2) + "\n")
    print("| window (0 = first stability window) | AUC | unstable over the stable p90 |\n|---:|---:|---:|")
    for r in sep:
        print(f"| {r['position']:+d} | {r['auc']:.3f} | {r['unstable_over_stable_p90']:.3f} |")
    print("\n| arm_phases | threshold | consecutive | stable alerted | unstable alerted |\n|---|---:|---:|---:|---:|")
    for r in rows:
        if r["stable_alerted"] <= 2 * a.max_false * r["stable"]:
            print(f"| {', '.join(r['arm_phases'])} | {r['threshold']:.3f} | {r['consecutive']} | "
                  f"{r['stable_alerted']} / {r['stable']} | {r['unstable_alerted']} / {r['unstable']} |")
    print(f"\nchoice (≤ {100 * a.max_false:.0f} % of stable episodes alerted): {best}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
