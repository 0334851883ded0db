"""`temu-models crossval` and `probe --folds` on a real (small) simulator dataset built by `temu dataset build`."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from sim_data import TEMU, built_dataset

RUN_JSON = Path(__file__).resolve().parents[2] / "models" / "default" / "run.json"
ERRORS_TOOL = Path(__file__).resolve().parents[2] / "models" / "tools" / "crossval_errors.py"
# The simulator's `calibrate` example, built beside `temu` by `cargo test --release` (which builds the examples).
CALIBRATE = Path(TEMU).resolve().parent / "examples" / "calibrate"


def _models(*args):
    return subprocess.run([sys.executable, "-m", "temu_models.cli", *args], capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_crossval_holds_every_object_out_once_with_its_own_normalisation_and_resumes(tmp_path):
    ds, out = built_dataset(tmp_path, seed=5), tmp_path / "cv"
    cfg = json.loads(RUN_JSON.read_text())
    cfg["train"].update(iterations=2, log_every=1)
    (tmp_path / "run.json").write_text(json.dumps(cfg))
    r = _models("crossval", "--dataset", str(ds), "--config", str(tmp_path / "run.json"), "--out", str(out),
                "--folds", "3")
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((out / "crossval.json").read_text())
    assert result["k"] == 3 and len(result["folds"]) == 3
    held = sorted(o for f in result["folds"] for o in f["objects"])
    assert len(held) == len(set(held)) >= 3, held
    assert result["n"] == sum(f["test"]["n"] for f in result["folds"])
    modalities = cfg["model"]["modalities"]
    assert set(result["ablations"]) == {"all", *(f"{s}-{m}" for s in ("only", "hide") for m in modalities)}
    # Each fold's model embeds the normalisation of its own training windows, not the dataset's objects split's.
    objects_spec = json.loads((ds / "specs" / "objects.json").read_text())
    norms = []
    for f in range(3):
        ck = torch.load(out / f"fold-{f}" / "checkpoint.pt", map_location="cpu", weights_only=True)
        norms.append(ck["spec"]["normalization"])
        assert ck["spec"]["normalization"] != objects_spec["normalization"]
        assert {k: v for k, v in ck["spec"].items() if k != "normalization"} == \
            {k: v for k, v in objects_spec.items() if k != "normalization"}
    assert norms[0] != norms[1] != norms[2]
    md = (out / "CROSSVAL.md").read_text()
    assert "# Leave-objects-out cross-validation" in md and "--folds 3" in md
    # A rerun reuses the finished folds: the same result, nothing retrained (the checkpoints untouched).
    stamp = [(out / f"fold-{f}" / "checkpoint.pt").stat().st_mtime_ns for f in range(3)]
    again = _models("crossval", "--dataset", str(ds), "--config", str(tmp_path / "run.json"), "--out", str(out),
                    "--folds", "3")
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads((out / "crossval.json").read_text())["accuracy"] == result["accuracy"]
    assert [(out / f"fold-{f}" / "checkpoint.pt").stat().st_mtime_ns for f in range(3)] == stamp
    # The observable oracle of an unseen object, from `calibrate`'s CSV of the same seed's episodes: joined by
    # robot and episode (its full oracle checked against the archive's), scored per fold; the folds reused.
    assert CALIBRATE.is_file(), f"{CALIBRATE}: build it with `cargo test --release` (or `cargo build --release -p " \
                                "temu-sim --example calibrate`)"
    empty = tmp_path / "default.toml"
    empty.write_text("")
    for seed in (5, 6):
        subprocess.run([str(CALIBRATE), "40", str(empty), str(tmp_path / f"unseen-{seed}.csv"), "--seed", str(seed)],
                       check=True, capture_output=True)
    unseen = _models("crossval", "--dataset", str(ds), "--config", str(tmp_path / "run.json"), "--out", str(out),
                     "--folds", "3", "--unseen-oracle", str(tmp_path / "unseen-5.csv"))
    assert unseen.returncode == 0, unseen.stderr[-3000:]
    assert [(out / f"fold-{f}" / "checkpoint.pt").stat().st_mtime_ns for f in range(3)] == stamp
    with_unseen = json.loads((out / "crossval.json").read_text())
    assert with_unseen["accuracy"] == result["accuracy"]
    assert 0.5 <= with_unseen["unseen_object_oracle_accuracy"] <= 1.0
    assert all(0.0 <= f["unseen_object_oracle_accuracy"] <= 1.0 for f in with_unseen["folds"])
    assert "unseen-object oracle" in (out / "CROSSVAL.md").read_text()
    # Each fold's test windows' calls (`predictions.csv`) name the simulator's episodes: their labels and oracles
    # are calibrate's for the same robot and episode; the pooled errors carry the unseen-object oracle's too.
    import csv

    sim = {(f"r{r['robot']}", r["episode"]): r for r in csv.DictReader((tmp_path / "unseen-5.csv").open())}
    rows = [r for f in range(3) for r in csv.DictReader((out / f"fold-{f}" / "predictions.csv").open())]
    assert len(rows) == result["n"] and len({(r["robot"], r["episode"]) for r in rows}) == result["n"]
    for r in rows:
        truth = sim[(r["robot"], r["episode"])]
        assert (r["object"], r["label"]) == (truth["object"], truth["unstable"])
        assert abs(float(r["oracle_p_unstable"]) - float(truth["oracle"])) < 1e-6
        assert abs(float(r["observable_oracle_p_unstable"]) - float(truth["observable_oracle"])) < 1e-6
    errors = with_unseen["errors"]
    assert errors["stable"]["n"] + errors["unstable"]["n"] == result["n"]
    assert sum(b["n"] for b in errors["by_object"]) == result["n"] and len(errors["by_object"]) == len(held)
    assert "unseen_object_oracle_accuracy" in errors["stable"] and "## Where the errors are" in (out / "CROSSVAL.md").read_text()
    # Another seed's episodes are not this archive's: refused, with what differs.
    other = _models("crossval", "--dataset", str(ds), "--config", str(tmp_path / "run.json"), "--out", str(out),
                    "--folds", "3", "--unseen-oracle", str(tmp_path / "unseen-6.csv"))
    assert other.returncode == 2 and "is of other episodes" in other.stderr, other.stderr[-2000:]
    # Where the errors sit in the hidden physics (`models/tools/crossval_errors.py`): every test window in one
    # command × weight cell, each cell's counts those of its windows; another seed's CSV refused.
    tool = [sys.executable, str(ERRORS_TOOL), str(out), "--calibrate-csv"]
    made = subprocess.run([*tool, str(tmp_path / "unseen-5.csv"), "--out", str(tmp_path / "errors.md")],
                          capture_output=True, text=True)
    assert made.returncode == 0, made.stderr[-2000:]
    cells = [line.split(" | ") for line in (tmp_path / "errors.md").read_text().splitlines()
             if line.startswith("| ") and " N | " in line and line.split(" | ")[1] in ("light", "medium", "heavy")]
    assert sum(int(c[2]) for c in cells) == result["n"]
    for c in cells:
        level, weight = float(c[0].strip("| N")), c[1]
        lo, hi = {"light": (0, 0.06), "medium": (0.06, 0.15), "heavy": (0.15, 99)}[weight]
        mine = [r for r in rows if float(sim[(r["robot"], r["episode"])]["force_level_n"]) == level
                and lo <= float(sim[(r["robot"], r["episode"])]["mass_kg"]) < hi]
        assert int(c[2]) == len(mine)
        assert c[3] == f"{100 * sum(int(r['label']) for r in mine) / len(mine):.1f} %"
        assert c[4] == f"{100 * sum(int(r['predicted']) for r in mine) / len(mine):.1f} %"
    # calibrate's oracle without the lever arm, scored on the run's windows.
    blind = sum((float(sim[(r["robot"], r["episode"])]["lever_blind_oracle"]) >= 0.5) == (r["label"] == "1") for r in rows)
    assert f"without the lever arm (calibrate's `lever_blind_oracle`) {100 * blind / len(rows):.1f} %" in made.stdout
    refused = subprocess.run([*tool, str(tmp_path / "unseen-6.csv")], capture_output=True, text=True)
    assert refused.returncode == 2 and "another seed or config" in refused.stderr, refused.stderr[-2000:]
    # --no-val: every other fold trains (two folds are enough), the last state is scored, the command says so.
    noval = _models("crossval", "--dataset", str(ds), "--config", str(tmp_path / "run.json"), "--out",
                    str(tmp_path / "noval"), "--folds", "2", "--no-val")
    assert noval.returncode == 0, noval.stderr[-3000:]
    r2 = json.loads((tmp_path / "noval" / "crossval.json").read_text())
    assert r2["val"] is False and r2["n"] == result["n"] and all(f["val"] is None for f in r2["folds"])
    md = (tmp_path / "noval" / "CROSSVAL.md").read_text()
    assert "no val part" in md and md.rstrip().endswith("--folds 2 --no-val\n```")
    # A config that trains on another split is refused with the field named.
    cfg["train"]["split"] = "random"
    (tmp_path / "random.json").write_text(json.dumps(cfg))
    bad = _models("crossval", "--dataset", str(ds), "--config", str(tmp_path / "random.json"), "--out", str(out))
    assert bad.returncode == 2 and "train.split" in bad.stderr


def test_probe_folds_on_a_built_dataset(tmp_path):
    ds, out = built_dataset(tmp_path, seed=6), tmp_path / "probe"
    r = _models("probe", "--dataset", str(ds), "--out", str(out), "--folds", "3")
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((out / "probe.json").read_text())
    folds = result["object_folds"]
    assert folds["k"] == 3 and sum(f["n"] for f in folds["folds"]) == folds["n"]
    assert "## Leave-objects-out, 3 folds of the objects" in (out / "PROBE.md").read_text()
    too_many = _models("probe", "--dataset", str(ds), "--out", str(out), "--folds", "400")
    assert too_many.returncode == 2 and "--folds" in too_many.stderr


TOOL = Path(__file__).resolve().parents[2] / "models" / "tools" / "probe_information.py"


def test_probe_information_joins_calibrates_truths_and_draws_the_learning_curve(tmp_path):
    ds, out = built_dataset(tmp_path, seed=7), tmp_path / "info"
    assert CALIBRATE.is_file(), f"{CALIBRATE}: build it with `cargo test --release`"
    empty = tmp_path / "default.toml"
    empty.write_text("")
    for seed in (7, 8):
        subprocess.run([str(CALIBRATE), "40", str(empty), str(tmp_path / f"cal-{seed}.csv"), "--seed", str(seed)],
                       check=True, capture_output=True)
    run = lambda *a: subprocess.run([sys.executable, str(TOOL), str(ds), "--folds", "3", *a], capture_output=True,
                                    text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    r = run("--fractions", "0.5,1", "--calibrate-csv", str(tmp_path / "cal-7.csv"), "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((out / "information.json").read_text())
    n = result["hidden"]["n"]
    assert [c["fraction"] for c in result["learning_curve"]["curve"]] == [0.5, 1.0]
    half, full = result["learning_curve"]["curve"]
    assert half["mean_train_windows"] < full["mean_train_windows"] == n * 2 / 3
    # Over objects: half of each fold's training objects with all their episodes; the whole share is the same fit.
    assert [c["fraction"] for c in result["object_curve"]["curve"]] == [0.5, 1.0]
    ohalf, ofull = result["object_curve"]["curve"]
    assert ohalf["mean_train_objects"] < ofull["mean_train_objects"] and ofull["accuracy"] == full["accuracy"]
    sets = {s["set"]: s for s in result["hidden"]["sets"]}
    assert list(sets) == ["all", "+ mass", "+ lever arm", "+ actual force", "+ friction", "+ actual force + friction",
                          "+ all four", "+ the friction margin log(μN / mg)", "+ log(grip force / lift step)",
                          "+ the grip margin (`model.margin`'s)", "+ logs of the gripper, lift-step and torque features"]
    assert sets["all"]["accuracy"] == full["accuracy"]
    # The lift step reads the object's weight; the window's step (the tool turning with the pose) does not.
    seen = result["weight_seen"]
    assert set(seen) == {"step Fz", "lift Fz"} and seen["lift Fz"] > 0.8 and abs(seen["step Fz"]) < seen["lift Fz"], seen
    assert all(0.0 <= v <= 1.0 for s in sets.values() for v in s["accuracy"].values())
    # Perfect perception: the probes on truths alone, over the same object folds. The first set recomputed here
    # from calibrate's rows (log command, one-hot pose), with the probe's own models and fold deal.
    pp = {s["set"]: s for s in result["perception"]["sets"]}
    assert list(pp) == ["command, pose", "command, pose, mass", "command, pose, the F/T's lift step (for the mass)",
                        "command, pose, mass, lever arm", "command, pose, the lift step, lever arm",
                        "command, pose, mass, lever arm, actual force, friction"]
    sys.path.insert(0, str(TOOL.parents[1]))
    import numpy as np
    from temu_models import probe
    from temu_models.data import load

    d = load(ds)
    sim7 = {(f"r{r['robot']}", int(r["episode"])): r for r in csv.DictReader((tmp_path / "cal-7.csv").open())}
    rows = [sim7[(rb, int(e))] for rb, e in zip(d.meta["robot"], d.meta["episode"])]
    poses = np.array([int(r["pose"]) for r in rows])
    x = np.column_stack([np.log([float(r["force_level_n"]) for r in rows]), np.eye(poses.max() + 1)[poses]])
    fold_of = probe.fold_of_objects(d.meta["object"], 3, 0)
    fold = np.array([fold_of[o] for o in d.meta["object"]])
    y = d.labels.astype(int)
    for name, make in probe._models(0).items():
        hits = 0
        for f in range(3):
            te = fold == f
            hits += int(np.sum(make().fit(x[~te], y[~te]).predict(x[te]) == y[te])) if len(set(y[~te])) > 1 \
                else int(np.sum(y[te] == y[~te][0]))
        assert pp["command, pose"]["accuracy"][name] == hits / len(y), (name, pp["command, pose"], hits)
    md = (out / "INFORMATION.md").read_text()
    assert "## Perfect perception" in md and "| command, pose, mass, lever arm |" in md
    assert "## Learning curve" in md and "## Learning curve over objects" in md and "| + lever arm |" in md and result["dataset_hash"] in md and "--folds 3" in md
    # Another seed's episodes are refused before any fitting.
    other = run("--fractions", "", "--calibrate-csv", str(tmp_path / "cal-8.csv"))
    assert other.returncode == 2 and "is of other episodes" in other.stderr, other.stderr[-2000:]
    # Without the CSV, the recast sensor features alone.
    alone = run("--fractions", "", "--out", str(tmp_path / "alone"))
    assert alone.returncode == 0, alone.stderr[-3000:]
    alone_result = json.loads((tmp_path / "alone" / "information.json").read_text())
    assert "perception" not in alone_result  # the truths need calibrate's CSV
    recast = [s["set"] for s in alone_result["hidden"]["sets"]]
    assert recast == ["all", "+ log(grip force / lift step)", "+ the grip margin (`model.margin`'s)",
                      "+ logs of the gripper, lift-step and torque features"]
    beyond = run("--fractions", "0.5,2")
    assert beyond.returncode == 2 and "--fractions" in beyond.stderr
