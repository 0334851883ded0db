"""Where does a dataset's gap to the observable oracle come from? Two questions of the probes' `all` features
(`temu_models.probe`), over the probe's leave-objects-out folds:

1. data: the learning curves — the probes fitted on the labels of a share of each fold's training episodes, and
   of a share of its training objects with all their episodes (`--fractions`; the features, PCA too, of all of
   them). Flat towards 1: more episodes of the same simulator would not close the gap; the objects' curve above
   the episodes' at the same training windows and still rising at 1: more objects might.
2. information: the same probes with simulator truths appended that no sensor reads exactly (`--calibrate-csv`:
   the CSV of the simulator's `calibrate` example for the archive's seed, joined by robot and episode and checked
   against the dataset's oracle): the object's mass, the grasp's lever arm, the actual grip force, the friction.
   A truth that closes most of the gap is one the sensors (or the features) do not show well enough. Without the
   CSV, and after the truths with it: the sensor features recast (logs, the grip-force-to-lift ratio) — what a
   probe gains from a feature that takes the physics' shape.
3. perfect perception (with `--calibrate-csv`): the same probes fitted on a few truths alone, no sensor feature —
   the command, the pose, the mass, the lever arm (logs of the positive ones; the pose one-hot), then the same with
   the F/T's lift step in place of the mass (with and without the lever arm), then with the actual force and the
   friction. What a model that read those truths exactly could reach with these probes and these training
   objects: near the observable oracle, the gap is the sensors' (what they show of the truths), not the data's.

    python models/tools/probe_information.py DATASET [--fractions 0.25,0.5,1] [--calibrate-csv CSV]
        [--folds 6] [--seed 0] [--out DIR]

Prints the tables; `--out DIR` also writes `DIR/information.json` and `DIR/INFORMATION.md`. Exit 2 on a bad
argument, dataset or CSV.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from temu_models import probe  # noqa: E402
from temu_models.probe import _pct  # noqa: E402
from temu_models.crossval import calibrate_columns  # noqa: E402
from temu_models.data import DatasetError, load  # noqa: E402

# calibrate's columns → their names here; the sets appended to `all`.
HIDDEN = {"mass_kg": "mass", "lever_arm_m": "lever arm", "actual_force_n": "actual force", "friction": "friction",
          "force_level_n": "command", "pose": "pose"}
SETS = {"+ mass": ["mass"], "+ lever arm": ["lever arm"], "+ actual force": ["actual force"],
        "+ friction": ["friction"], "+ actual force + friction": ["actual force", "friction"],
        "+ all four": ["mass", "lever arm", "actual force", "friction"],
        "+ the friction margin log(μN / mg)": ["margin"]}
# Sensor features recast, no truth in them (no fitting either: computed on every window at once).
DERIVED = {"+ log(grip force / lift step)": ["grip/lift"],
           "+ the grip margin (`model.margin`'s)": ["grip margin"],
           "+ logs of the gripper, lift-step and torque features": ["logs"]}
G = 9.81
# Question 3: sets of truths fitted alone (`perfect_perception`); "lift step" is the F/T's view of the mass.
PERCEPTION = {"command, pose": ["command", "pose"],
              "command, pose, mass": ["command", "pose", "mass"],
              "command, pose, the F/T's lift step (for the mass)": ["command", "pose", "lift step"],
              "command, pose, mass, lever arm": ["command", "pose", "mass", "lever arm"],
              "command, pose, the lift step, lever arm": ["command", "pose", "lift step", "lever arm"],
              "command, pose, mass, lever arm, actual force, friction": ["command", "pose", "mass", "lever arm",
                                                                          "actual force", "friction"]}


def perfect_perception(ds, hidden: dict[str, np.ndarray], nf: dict[str, np.ndarray], k: int, seed: int) -> dict:
    """Question 3: the probes (`probe._hits`) on each `PERCEPTION` set alone over the probe's object folds
    (`probe.object_folds`' deal), pooled: logs of the command, mass, lever arm, actual force and friction and of the
    |lift step along z| over g (`probe.lift_step`, in kg), the pose one-hot."""
    _, fold = probe._folds(ds, k, seed)
    pose = np.rint(hidden["pose"]).astype(int)
    if (pose < 0).any() or not np.allclose(pose, hidden["pose"]):
        raise ValueError("--calibrate-csv: its pose column is not a pose index")
    lift = np.abs(nf["ft"][:, probe.FT_COLUMNS.index("lift Fz")]) / G
    cols = {c: np.log(np.maximum(hidden[c], 1e-6))[:, None]
            for c in ("command", "mass", "lever arm", "actual force", "friction")}
    cols["lift step"] = np.log(np.maximum(lift, 1e-4))[:, None]  # 0.1 g: a step lost in the noise
    cols["pose"] = np.eye(pose.max() + 1)[pose]
    y = ds.labels.astype(int)
    rows = []
    for name, want in PERCEPTION.items():
        x = np.concatenate([cols[c] for c in want], axis=1)
        hits: dict[str, int] = {}
        for f in range(k):
            te = fold == f
            for m, h in probe._hits(x[~te], y[~te], x[te], y[te], seed).items():
                hits[m] = hits.get(m, 0) + h
        rows.append({"set": name, "truths": want, "accuracy": {m: h / len(ds) for m, h in hits.items()}})
    return {"k": k, "seed": seed, "n": len(ds), "observable_oracle_accuracy": probe.observable_oracle_accuracy(ds),
            "sets": rows}


def derived(ds, nf: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Per window: log(measured grip force / |lift step along z|), and log|x| of the gripper features (width, force,
    command), the F/T lift step (x, y, z: `probe.lift_step`) and the torque magnitude (`probe.numeric_features`'
    columns; `nf`: those features when already computed); `probe.grip_margin` (measured force and command, what
    `model.margin` gives the model) at the last present proprio timestep."""
    nf = probe.numeric_features(ds) if nf is None else nf
    g, ft = nf["gripper"], nf["ft"]
    gcol, fcol = probe.GRIPPER_COLUMNS.index, probe.FT_COLUMNS.index
    log = lambda x: np.log(np.abs(x) + 1e-3)  # noqa: E731
    lifts = [fcol(f"lift {c}") for c in ("Fx", "Fy", "Fz")]
    margin = probe.grip_margin(ds)
    return {"grip/lift": log(g[:, gcol("force")]) - log(ft[:, fcol("lift Fz")]),
            "grip margin": margin[np.arange(len(ds)), probe._last_present(ds.masks["proprio"])],
            "logs": log(np.concatenate([g, ft[:, lifts], ft[:, [fcol("torque")]]], axis=1))}


def weight_seen(ft: np.ndarray, mass_kg: np.ndarray) -> dict[str, float]:
    """How well the F/T features along z (`probe.numeric_features`' `ft`) show the object's weight m·g: each one's
    correlation with it over the windows (`step Fz`, the window's last second minus its first, and `lift Fz`)."""
    w = mass_kg * G
    return {c: float(np.corrcoef(ft[:, probe.FT_COLUMNS.index(c)], w)[0, 1]) for c in ("step Fz", "lift Fz")}


def markdown(result: dict) -> str:
    lines = [f"Dataset `{result['dataset']}` (sha256 `{result['dataset_hash']}`), {result['folds']} object folds, "
             f"seed {result['seed']}; decision windows, each scored once.", ""]
    if "learning_curve" in result:
        lc = result["learning_curve"]
        lines += ["## Learning curve (`all`)", "", "| share of the training episodes | training windows (mean per fold) "
                  "| logistic | boosted |", "|---:|---:|---:|---:|"]
        for r in lc["curve"]:
            lines.append(f"| {r['fraction']:g} | {r['mean_train_windows']:.0f} | {_pct(r['accuracy']['logistic'])} | "
                         f"{_pct(r['accuracy']['boosted'])} |")
        lines += ["", f"Observable oracle: {_pct(lc['observable_oracle_accuracy'])}.", ""]
    if "object_curve" in result:
        lines += ["## Learning curve over objects (`all`: every episode of a share of each fold's training objects)", "",
                  "| share of the training objects | objects (mean per fold) | training windows (mean per fold) "
                  "| logistic | boosted |", "|---:|---:|---:|---:|---:|"]
        for r in result["object_curve"]["curve"]:
            lines.append(f"| {r['fraction']:g} | {r['mean_train_objects']:.1f} | {r['mean_train_windows']:.0f} | "
                         f"{_pct(r['accuracy']['logistic'])} | {_pct(r['accuracy']['boosted'])} |")
        lines += [""]
    if "weight_seen" in result:
        lines += ["## What the F/T features show of the object's weight", "",
                  "Correlation with m·g over the windows (mass from calibrate's CSV): "
                  + "; ".join(f"`{c}` {v:+.3f}" for c, v in result["weight_seen"].items())
                  + " (`step Fz`: the window's last second minus its first; `lift Fz`: `probe.lift_step`).", ""]
    if "hidden" in result:
        h = result["hidden"]
        lines += ["## `all` with features appended (simulator truths from calibrate's CSV; sensor features recast)", "", "| features | logistic | boosted |", "|---|---:|---:|"]
        for r in h["sets"]:
            lines.append(f"| {r['set']} | {_pct(r['accuracy']['logistic'])} | {_pct(r['accuracy']['boosted'])} |")
        lines += ["", f"Observable oracle {_pct(h['observable_oracle_accuracy'])} (knows the object, the pose, the "
                  f"command, the lever arm and the state at the shake's start; redraws friction and actual force), "
                  f"full-information oracle {_pct(h['oracle_accuracy'])}.", ""]
    if "perception" in result:
        pp = result["perception"]
        lines += ["## Perfect perception: the probes on truths alone, no sensor feature but the lift step", "",
                  "| truths (logs; the pose one-hot) | logistic | boosted |", "|---|---:|---:|"]
        for r in pp["sets"]:
            lines.append(f"| {r['set']} | {_pct(r['accuracy']['logistic'])} | {_pct(r['accuracy']['boosted'])} |")
        lines += ["", f"Observable oracle {_pct(pp['observable_oracle_accuracy'])}. The command is calibrate's "
                  "`force_level_n`, the pose its `pose`; the lift step (`probe.lift_step`'s z over g) is the one "
                  "sensor feature, in place of the mass.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="probe_information.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--fractions", default="0.25,0.5,1",
                    help="shares of each fold's training episodes, comma-separated, in (0, 1]; empty: no curve")
    ap.add_argument("--calibrate-csv", help="calibrate's CSV of the archive's episodes (its seed and config)")
    ap.add_argument("--folds", type=int, default=probe.OBJECT_FOLDS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    try:
        fractions = [float(f) for f in a.fractions.split(",") if f.strip()]
    except ValueError:
        ap.error(f"--fractions: {a.fractions!r} is not a comma-separated list of numbers")
    if any(not 0.0 < f <= 1.0 for f in fractions):
        ap.error(f"--fractions: every share must lie in (0, 1], not {a.fractions}")
    try:
        ds = load(a.dataset)
        result: dict = {"dataset": a.dataset, "dataset_hash": ds.hash, "folds": a.folds, "seed": a.seed}
        hidden = None
        if a.calibrate_csv:  # read first: a wrong CSV is refused before minutes of fitting
            cols = calibrate_columns(ds, a.calibrate_csv, tuple(HIDDEN), flag="--calibrate-csv")
            hidden = {HIDDEN[c]: v for c, v in cols.items()}
            hidden["margin"] = np.log(hidden["friction"] * hidden["actual force"] / (hidden["mass"] * G))
        folds = probe.fold_features(ds, a.folds, a.seed)  # the features once, for both questions
        if fractions:
            result["learning_curve"] = probe.learning_curve(ds, fractions, a.folds, a.seed, folds=folds)
            result["object_curve"] = probe.learning_curve(ds, fractions, a.folds, a.seed, folds=folds, by="objects")
        # The truths' sets only with calibrate's CSV; the recast sensor features always.
        nf = probe.numeric_features(ds)  # once, for the weight's correlations and the recast features
        if hidden:
            result["weight_seen"] = weight_seen(nf["ft"], hidden["mass"])
        result["hidden"] = probe.with_hidden(ds, (hidden or {}) | derived(ds, nf), (SETS if hidden else {}) | DERIVED,
                                             a.folds, a.seed, folds=folds)
        if hidden:
            result["perception"] = perfect_perception(ds, hidden, nf, a.folds, a.seed)
    except (DatasetError, ValueError, OSError) as err:
        print(f"probe_information.py: {err}", file=sys.stderr)
        return 2
    text = markdown(result)
    print(text)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "information.json").write_text(json.dumps(result, indent=1) + "\n")
        command = "python models/tools/probe_information.py " + shlex.join(argv if argv is not None else sys.argv[1:])
        (out / "INFORMATION.md").write_text("# Where the probes' gap to the oracle comes from\n\n" + text
                                            + f"\nRerun:\n\n```sh\n{command}\n```\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
