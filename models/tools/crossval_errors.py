"""Where a crossval's errors sit in the simulator's hidden physics: each fold's `predictions.csv` (`temu-models
crossval`: one row per test window, the model's logit and call, both oracles' P(unstable)) joined by robot and
episode to the simulator's `calibrate` CSV of the same episodes (the grasp-force command level, the object's mass,
the lever arm, the actual force, the friction).

1. By command level × the object's weight (light < 60 g, medium < 150 g, heavy): the windows, their unstable share,
   the share the model calls unstable and the share the observable oracle does (P ≥ 0.5), and both accuracies — a
   model that calls by the command and not by the weight shows as a call share that follows the rows' command and
   not their unstable share.
2. The cells (object × command level) with the most false alarms, against the observable oracle's.
3. The false alarms on the stable windows the observable oracle is sure of (P < 0.1) against the model's correct
   calls on those windows: the medians of the hidden physics.

With a calibrate CSV that has `lever_blind_oracle` (the observable oracle that also redraws where the grasp sits on
the object), each run's header gives its accuracy beside the model's and the observable oracle's.

    python models/tools/crossval_errors.py RUN [RUN ...] --calibrate-csv CSV [--out FILE.md]

RUN: a crossval output directory (`fold-*/predictions.csv`). Prints markdown; `--out` also writes it. Exit 2 on a
missing or malformed file, a window without its calibrate row, or a label that is not calibrate's.
"""

from __future__ import annotations

import argparse
import csv
import shlex
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from temu_models.crossval import read_calibrate_csv  # noqa: E402
from temu_models.data import DatasetError  # noqa: E402

WEIGHTS = (("light", 0.0, 0.06), ("medium", 0.06, 0.15), ("heavy", 0.15, float("inf")))  # mass_kg bins
HIDDEN = ("force_level_n", "mass_kg", "lever_arm_m", "actual_force_n", "friction")
SURE = 0.1  # the observable oracle is sure a window is stable below this P(unstable)


class InputError(Exception):
    pass


def _read_csv(path: Path, need: set[str]) -> list[dict[str, str]]:
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as e:
        raise InputError(f"{path}: {e.strerror}") from None
    if not rows or not need <= set(rows[0]):
        raise InputError(f"{path}: needs the columns {', '.join(sorted(need))}")
    return rows


def load(run: Path, calibrate: dict[tuple[str, int], dict[str, str]]) -> dict[str, np.ndarray]:
    """A run's test windows over all its folds, with calibrate's hidden columns beside them."""
    files = sorted(run.glob("fold-*/predictions.csv"))
    if not files:
        raise InputError(f"{run}: no fold-*/predictions.csv (a `temu-models crossval` output directory)")
    rows = [r for f in files for r in _read_csv(f, {"robot", "episode", "object", "label", "predicted",
                                                     "observable_oracle_p_unstable"})]
    out: dict[str, list] = {k: [] for k in ("object", "label", "predicted", "observable", "lever_blind", *HIDDEN)}
    for r in rows:
        try:
            key = (r["robot"], int(r["episode"]))
            label, predicted = int(r["label"]), int(r["predicted"])
            obs = float(r["observable_oracle_p_unstable"])
        except ValueError as e:
            raise InputError(f"{run}: a malformed predictions row ({e})") from None
        cal = calibrate.get(key)
        if cal is None:
            raise InputError(f"{run}: robot {r['robot']} episode {r['episode']} has no row in the calibrate CSV "
                             "(the CSV of another seed or config?)")
        if (cal["object"], int(cal["unstable"])) != (r["object"], label):
            raise InputError(f"{run}: robot {r['robot']} episode {r['episode']}: {r['object']}, label {label}; "
                             f"calibrate says {cal['object']}, {cal['unstable']} (the CSV of another seed or config?)")
        out["object"].append(r["object"])
        out["label"].append(label)
        out["predicted"].append(predicted)
        out["observable"].append(obs)
        for c in HIDDEN:
            out[c].append(float(cal[c]))
        # Calibrate's observable oracle without the lever arm (`physics::lever_blind_oracle`), where the CSV has it.
        out["lever_blind"].append(float(cal["lever_blind_oracle"]) if cal.get("lever_blind_oracle") else np.nan)
    return {k: np.asarray(v) for k, v in out.items()}


def read_calibrate(path: Path) -> dict[tuple[str, int], dict[str, str]]:
    try:
        return read_calibrate_csv(path, {"object", "unstable", *HIDDEN}, flag="--calibrate-csv")
    except DatasetError as e:
        raise InputError(str(e)) from None


def weight_class(mass_kg: np.ndarray) -> np.ndarray:
    out = np.empty(len(mass_kg), dtype=object)
    for name, lo, hi in WEIGHTS:
        out[(mass_kg >= lo) & (mass_kg < hi)] = name
    return out


def _pct(v: float) -> str:
    return f"{100 * v:.1f} %"


def markdown(run: str, w: dict[str, np.ndarray], top: int = 8) -> str:
    y, called, obs = w["label"], w["predicted"] == 1, w["observable"] >= 0.5
    lines = [f"## `{run}` ({len(y)} test windows)", "", f"Accuracy {_pct(np.mean(called == y))}; observable oracle "
             f"{_pct(np.mean(obs == y))}" + ("" if np.isnan(w["lever_blind"]).any() else
             f"; observable oracle without the lever arm (calibrate's `lever_blind_oracle`) "
             f"{_pct(np.mean((w['lever_blind'] >= 0.5) == y))}") + ".", "",
             "| command | weight | windows | unstable | model calls unstable | observable oracle calls unstable "
             "| model accuracy | observable oracle accuracy |", "|---:|---|---:|---:|---:|---:|---:|---:|"]
    weights = weight_class(w["mass_kg"])
    for level in sorted(set(w["force_level_n"])):
        for name, _, _ in WEIGHTS:
            s = (w["force_level_n"] == level) & (weights == name)
            if not s.any():
                continue
            lines.append(f"| {level:g} N | {name} | {s.sum()} | {_pct(y[s].mean())} | {_pct(called[s].mean())} | "
                         f"{_pct(obs[s].mean())} | {_pct(np.mean(called[s] == y[s]))} | {_pct(np.mean(obs[s] == y[s]))} |")
    lines += ["", f"Light: under {WEIGHTS[1][1] * 1000:.0f} g; medium: under {WEIGHTS[2][1] * 1000:.0f} g. "
              "The command is calibrate's `force_level_n`.", "",
              "| object | command | windows (stable) | model's false alarms | observable oracle's |", "|---|---:|---:|---:|---:|"]
    ranked = []
    for o, level in dict.fromkeys(zip(w["object"], w["force_level_n"])):
        s = (w["object"] == o) & (w["force_level_n"] == level)
        stable = s & (y == 0)
        ranked.append((int(np.sum(called & stable)), int(np.sum(obs & stable)), o, level, int(s.sum()), int(stable.sum())))
    ranked.sort(key=lambda r: (-r[0], r[1], r[2], r[3]))
    for fa, ofa, o, level, n, ns in ranked[:top]:
        lines.append(f"| {o} | {level:g} N | {n} ({ns}) | {fa} | {ofa} |")
    sure = (w["observable"] < SURE) & (y == 0)
    fa, ok = sure & called, sure & ~called
    lines += ["", f"Stable windows the observable oracle is sure of (P < {SURE:g}): {sure.sum()}; the model's false "
              f"alarms on them: {fa.sum()}.", ""]
    if fa.any() and ok.any():
        lines += ["| median of | false alarms | correct calls |", "|---|---:|---:|"]
        for c in HIDDEN:
            lines.append(f"| `{c}` | {np.median(w[c][fa]):.3g} | {np.median(w[c][ok]):.3g} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="crossval_errors.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="crossval output directories")
    ap.add_argument("--calibrate-csv", required=True, help="calibrate's CSV of the dataset's episodes")
    ap.add_argument("--top", type=int, default=8, help="object × command cells listed (most false alarms first)")
    ap.add_argument("--out", help="also write the markdown here")
    a = ap.parse_args(argv)
    try:
        cal = read_calibrate(Path(a.calibrate_csv))
        parts = ["# Where the crossvals' errors are, in the simulator's hidden physics", "",
                 "`python models/tools/crossval_errors.py " + " ".join(shlex.quote(x) for x in (argv or sys.argv[1:])) + "`", ""]
        for run in a.runs:
            parts.append(markdown(run, load(Path(run), cal), a.top))
    except InputError as err:
        print(f"crossval_errors.py: {err}", file=sys.stderr)
        return 2
    text = "\n".join(parts)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
