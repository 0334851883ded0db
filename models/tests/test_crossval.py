"""`temu-models crossval` holds every object out once, normalises each fold with its own training windows only,
and finds the information a run config can learn."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from temu_models import crossval as cv
from temu_models import data
from temu_models.config import ConfigError
from temu_models.data import Dataset
from temu_models.probe import _folds

from test_recipes import Builds, small_cfg

T = 4
OBJECTS = 9


def dataset(n=360, seed=0) -> Dataset:
    """A frames-layout-like dataset: raw ft / proprio (ft's z force carries the label), an object per window, both
    oracles, and a spec whose normalisation was (wrongly, on purpose) fitted on every window."""
    rng = np.random.default_rng(seed)
    labels = (rng.random(n) < 0.35).astype(np.float32)
    ft = rng.normal(loc=3.0, scale=2.0, size=(n, T, 5, 6)).astype(np.float32)
    ft[:, :, :, 2] += 4.0 * labels[:, None, None]
    proprio = rng.normal(loc=-1.0, scale=0.5, size=(n, T, 15)).astype(np.float32)
    proprio[:, :, 14] = 7.0  # a constant channel keeps std 1
    masks = {"ft": np.ones((n, T), np.float32), "proprio": np.ones((n, T), np.float32)}
    masks["ft"][: n // 10, 0] = 0.0
    ft[: n // 10, 0] = 0.0
    raw = {"ft": ft, "proprio": proprio}
    everything = {f"{k}_{s}": list(np.maximum(getattr(v.reshape(-1, v.shape[-1]), s)(axis=0), 1e-3 if s == "std" else -np.inf)
                                   .astype(float)) for k, v in raw.items() for s in ("mean", "std")}
    spec = {"normalization": everything}
    inputs = {k: data._standardised(k, v, masks[k], spec) for k, v in raw.items()}
    objects = np.array([f"obj{i % OBJECTS}" for i in range(n)], dtype=object)
    part = np.where(np.arange(n) % 5 == 0, "test", "train")
    oracle = np.array([0.8 if y else 0.2 for y in labels], dtype=object)
    meta = {"object": objects, "oracle_p_unstable": oracle, "observable_oracle_p_unstable": oracle,
            "kind": np.array(["decision"] * n, dtype=object)}
    info = {"inputs": {k: list(v.shape[1:]) for k, v in inputs.items()}, "spec_id": "all", "split_specs": {}}
    return Dataset(root=Path("synthetic"), spec=spec, info=info, inputs=inputs, masks=masks, labels=labels,
                   splits={r: part for r in ("random", "objects", "poses")}, meta=meta, hash="cd" * 32, raw=raw,
                   split_specs={}, normalized_for=None)


def test_a_fold_trains_on_other_objects_and_is_normalised_by_its_training_windows_only():
    ds = dataset()
    _, fold = _folds(ds, 3, 0)
    fds = cv.fold_dataset(ds, fold, 1, 3)
    parts = fds.splits["objects"]
    objs = {p: set(ds.meta["object"][parts == p]) for p in ("train", "val", "test")}
    assert objs["test"] == set(ds.meta["object"][fold == 1]) and objs["val"] == set(ds.meta["object"][fold == 2])
    assert not (objs["train"] & objs["test"]) and not (objs["train"] & objs["val"]) and not (objs["val"] & objs["test"])
    train = parts == "train"
    for name in ("ft", "proprio"):
        x = fds.inputs[name][train][fds.masks[name][train] > 0].reshape(-1, fds.inputs[name].shape[-1])
        live = np.arange(x.shape[1]) != (14 if name == "proprio" else -1)
        assert np.allclose(x[:, live].mean(axis=0), 0.0, atol=1e-4) and np.allclose(x[:, live].std(axis=0), 1.0, atol=1e-3)
    assert fds.spec["normalization"]["proprio_std"][14] == 1.0  # the constant channel
    # Masked timesteps stay 0; the statistics ignore them.
    assert (fds.inputs["ft"][: len(ds) // 10, 0] == 0).all()
    # No test or val value enters the normalisation: changing them changes nothing of it.
    raw = {k: v.copy() for k, v in ds.raw.items()}
    raw["ft"][~train] += 100.0
    other = Dataset(**{**ds.__dict__, "raw": raw})
    assert cv.fold_dataset(other, fold, 1, 3).spec["normalization"] == fds.spec["normalization"]
    assert fds.normalized_for == "objects" and fds.split_specs == {"objects": fds.spec}


def test_crossval_tests_every_window_once_finds_the_information_and_reuses_finished_folds(tmp_path):
    ds = dataset()
    cfg = small_cfg(split="objects", iterations=40)
    builds = Builds()
    r = cv.crossval(ds, cfg, tmp_path, k=3, build_model=builds, command="temu-models crossval --dataset D --config C --out O")
    assert builds.calls == 3 and r["k"] == 3 and len(r["folds"]) == 3
    assert sum(f["test"]["n"] for f in r["folds"]) == r["n"] == len(ds)
    held = [o for f in r["folds"] for o in f["objects"]]
    assert sorted(held) == sorted(set(ds.meta["object"]))
    assert r["accuracy"] > r["majority"] + 0.15, (r["accuracy"], r["majority"])
    pooled = np.dot([f["test"]["accuracy"] for f in r["folds"]], [f["test"]["n"] for f in r["folds"]]) / len(ds)
    assert abs(r["accuracy"] - pooled) < 1e-12
    assert r["observable_oracle_accuracy"] == 1.0
    for f in r["folds"]:  # where the fold's best val loss was: its checkpoint's
        ck = torch.load(tmp_path / f"fold-{f['fold']}" / "checkpoint.pt", map_location="cpu", weights_only=True)
        assert f["best_iteration"] == ck["best_iteration"] >= 0
    assert r["minus_observable_oracle"]["min"] <= r["minus_observable_oracle"]["max"] <= 0.0
    md = (tmp_path / "CROSSVAL.md").read_text()
    assert "sha256 `" + "cd" * 32 in md and "| 2 |" in md and "obj0" in md
    assert md.rstrip().endswith("temu-models crossval --dataset D --config C --out O\n```")
    assert json.loads((tmp_path / "crossval.json").read_text())["accuracy"] == r["accuracy"]
    # The ablations, pooled over every fold's test windows: the label is in ft's z force, so hiding ft leaves
    # about the majority class and hiding proprio (noise) costs about nothing.
    ab = r["ablations"]
    assert set(ab) == {"all", "only-ft", "only-proprio", "hide-ft", "hide-proprio"}
    assert abs(ab["all"] - r["accuracy"]) < 1e-9
    assert ab["hide-ft"] < r["majority"] + 0.05 < ab["all"] - 0.1, ab
    assert ab["hide-proprio"] > ab["all"] - 0.05 and ab["only-ft"] > ab["all"] - 0.05, ab
    assert "| all but ft |" in md and "| only proprio |" in md
    # A rerun into the same folder reuses every finished fold: nothing trains again, same figures.
    again = Builds()
    assert cv.crossval(ds, cfg, tmp_path, k=3, build_model=again)["accuracy"] == r["accuracy"] and again.calls == 0
    # A finished fold without ablations (an older result) gets them from its checkpoint, without training.
    res0 = tmp_path / "fold-0" / "result.json"
    old = json.loads(res0.read_text())
    res0.write_text(json.dumps({k: v for k, v in old.items() if k != "ablations"}))
    loads = Builds()
    assert cv.crossval(ds, cfg, tmp_path, k=3, build_model=loads)["ablations"] == ab and loads.calls == 1
    assert json.loads(res0.read_text())["ablations"] == old["ablations"]
    # Another deal of the objects (another seed) is not mistaken for the finished one.
    other = Builds()
    cv.crossval(ds, cfg, tmp_path, k=3, seed=5, build_model=other)
    assert other.calls == 3


def test_without_a_val_part_every_other_fold_trains_for_the_configs_iterations(tmp_path):
    ds = dataset()
    _, fold = _folds(ds, 3, 0)
    fds = cv.fold_dataset(ds, fold, 1, 3, val=False)
    parts = fds.splits["objects"]
    assert not (parts == "val").any() and set(parts[fold == 1]) == {"test"} and set(parts[fold != 1]) == {"train"}
    # The normalisation is the bigger training part's, and the spec says which deal it is.
    train = parts == "train"
    mean, _ = cv._stats(ds.raw["ft"][train], ds.masks["ft"][train])
    assert fds.spec["normalization"]["ft_mean"] == mean != cv.fold_dataset(ds, fold, 1, 3).spec["normalization"]["ft_mean"]
    assert fds.info["spec_id"] == "objects-fold-1-of-3-no-val"

    cfg = small_cfg(split="objects", iterations=40)
    r = cv.crossval(ds, cfg, tmp_path / "noval", k=3, build_model=Builds(), val=False)
    assert r["val"] is False and sum(f["test"]["n"] for f in r["folds"]) == len(ds)
    assert r["accuracy"] > r["majority"] + 0.15, (r["accuracy"], r["majority"])
    for f in r["folds"]:  # the last state, trained for exactly the config's iterations, is what is scored
        ck = torch.load(tmp_path / "noval" / f"fold-{f['fold']}" / "checkpoint.pt", map_location="cpu", weights_only=True)
        assert f["val"] is None and f["val_objects"] == [] and f["best_iteration"] == -1
        assert ck["iteration"] == 40 and ck["best_iteration"] == -1
    md = (tmp_path / "noval" / "CROSSVAL.md").read_text()
    assert "no val part" in md and "| 0 | " in md and "| — |" in md
    # Two folds are enough without a val part; a with-val run's finished folds are not taken for these.
    assert len(cv.crossval(ds, cfg, tmp_path / "two", k=2, build_model=Builds(), val=False)["folds"]) == 2
    with_val = Builds()
    cv.crossval(ds, cfg, tmp_path / "noval", k=3, build_model=with_val)
    assert with_val.calls == 3
    again = Builds()
    cv.crossval(ds, cfg, tmp_path / "noval", k=3, build_model=again, val=False)
    assert again.calls == 3  # the with-val run replaced them: trained again, not mixed up


def test_crossval_refuses_what_it_cannot_do(tmp_path):
    ds = dataset()
    with pytest.raises(ConfigError, match="train.split"):
        cv.crossval(ds, small_cfg(split="random"), tmp_path, k=3)
    with pytest.raises(ConfigError, match="at least 3"):
        cv.crossval(ds, small_cfg(split="objects"), tmp_path, k=2)
    with pytest.raises(ConfigError, match="at least 2"):
        cv.crossval(ds, small_cfg(split="objects"), tmp_path, k=1, val=False)
    with pytest.raises(ConfigError, match=f"k must be in 2..{OBJECTS}"):
        cv.crossval(ds, small_cfg(split="objects"), tmp_path, k=OBJECTS + 1)
    rows = Dataset(**{**ds.__dict__, "raw": {}})
    with pytest.raises(data.DatasetError, match="raw ft / proprio"):
        cv.crossval(rows, small_cfg(split="objects"), tmp_path, k=3)


def test_each_fold_keeps_its_test_windows_calls_and_the_errors_are_pooled_by_class_and_object(tmp_path):
    import csv

    ds = dataset()
    n = len(ds)
    ds.meta["robot"] = np.array([f"r{i % 2}" for i in range(n)], dtype=object)
    ds.meta["episode"] = np.arange(n) // 2
    # An observable oracle sure of every third window, unsure of the rest, and wrong on every seventh.
    y = ds.labels.astype(bool)
    i = np.arange(n)
    says = y != (i % 7 == 3)
    obs = np.where(says, np.where(i % 3 == 0, 0.95, 0.8), np.where(i % 3 == 0, 0.05, 0.2))
    ds.meta["observable_oracle_p_unstable"] = obs.astype(object)
    unseen = np.where(y != (i % 5 == 0), 0.75, 0.25)
    cfg = small_cfg(split="objects", iterations=40)
    out = tmp_path / "cv"
    r = cv.crossval(ds, cfg, out, k=3, build_model=Builds(), unseen_oracle=unseen)
    fold_of, fold = _folds(ds, 3, 0)
    called = np.full(n, -1)
    for f in r["folds"]:
        with (out / f"fold-{f['fold']}" / cv.PREDICTIONS).open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        windows = np.array([int(row["window"]) for row in rows])
        assert np.array_equal(windows, np.flatnonzero(fold == f["fold"]))
        assert [row["object"] for row in rows] == list(ds.meta["object"][windows])
        assert [int(row["label"]) for row in rows] == list(y[windows].astype(int))
        assert [row["robot"] + "/" + row["episode"] for row in rows] == [
            f"{ds.meta['robot'][w]}/{ds.meta['episode'][w]}" for w in windows]
        calls = np.array([int(row["predicted"]) for row in rows])
        assert np.array_equal(calls, np.array([float(row["logit"]) >= 0 for row in rows]).astype(int))
        # The calls are the ones the fold's test accuracy counted.
        assert np.mean(calls == y[windows]) == f["test"]["accuracy"]
        called[windows] = calls
    assert (called >= 0).all()
    called = called.astype(bool)
    e = r["errors"]
    for name, part in (("stable", ~y), ("unstable", y)):
        c = e[name]
        assert c["n"] == part.sum() and c["unstable"] == (part & y).sum()
        assert c["accuracy"] == np.mean(called[part] == y[part])
        assert c["false_alarms"] == (called & ~y & part).sum() and c["misses"] == (~called & y & part).sum()
        assert c["observable_oracle_accuracy"] == np.mean(says[part] == y[part])
        assert c["observable_oracle_false_alarms"] == (says & ~y & part).sum()
        assert c["unseen_object_oracle_accuracy"] == np.mean((unseen[part] >= 0.5) == y[part])
        assert c["oracle_accuracy"] == 1.0
    sure = i % 3 == 0
    assert e["sure"]["n"] == sure.sum() and e["sure"]["share"] == sure.mean()
    assert e["sure"]["accuracy"] == np.mean(called[sure] == y[sure])
    assert e["sure"]["observable_oracle_accuracy"] == np.mean(says[sure] == y[sure])
    objs = e["by_object"]
    assert sorted(b["object"] for b in objs) == sorted(set(ds.meta["object"])) and sum(b["n"] for b in objs) == n
    gaps = [b["accuracy"] - b["observable_oracle_accuracy"] for b in objs]
    assert gaps == sorted(gaps)
    for b in objs:
        at = ds.meta["object"] == b["object"]
        assert b["fold"] == fold_of[b["object"]] and b["n"] == at.sum()
        assert b["accuracy"] == np.mean(called[at] == y[at]) and b["misses"] == (~called & y & at).sum()
        assert b["observable_oracle_misses"] == (~says & y & at).sum()
    md = (out / "CROSSVAL.md").read_text()
    assert "## Where the errors are" in md and f"| {objs[0]['object']} | {objs[0]['fold']} | {objs[0]['n']} |" in md
    assert md.index(f"| {objs[0]['object']} |") < md.index(f"| {objs[-1]['object']} |")
    assert f"Stable windows ({e['stable']['n']}): **{100 * e['stable']['accuracy']:.1f} %**" in md
    assert json.loads((out / "crossval.json").read_text())["errors"] == json.loads(json.dumps(e))
    # A finished fold without its predictions (an older result) gets them from its checkpoint: the same rows.
    first = (out / "fold-0" / cv.PREDICTIONS).read_bytes()
    (out / "fold-0" / cv.PREDICTIONS).unlink()
    loads = Builds()
    assert cv.crossval(ds, cfg, out, k=3, build_model=loads, unseen_oracle=unseen)["errors"] == e and loads.calls == 1
    assert (out / "fold-0" / cv.PREDICTIONS).read_bytes() == first
    # Without the unseen-object oracle, no such figures; nothing is loaded or trained when every fold has its rows.
    again = Builds()
    plain = cv.crossval(ds, cfg, out, k=3, build_model=again)["errors"]
    assert again.calls == 0 and "unseen_object_oracle_accuracy" not in plain["stable"]
    # A fold with neither its predictions nor its checkpoint: no pooled errors (not the other folds' alone).
    (out / "fold-1" / cv.PREDICTIONS).unlink()
    (out / "fold-1" / "checkpoint.pt").unlink()
    assert cv.crossval(ds, cfg, out, k=3, build_model=Builds())["errors"] is None
    assert "Where the errors are" not in (out / "CROSSVAL.md").read_text()


def _calibrate_csv(path: Path, ds: Dataset, unseen: np.ndarray, oracle=None) -> Path:
    """A CSV laid out as the simulator's `calibrate` example writes it (the columns the join reads and more)."""
    oracle = ds.meta["oracle_p_unstable"] if oracle is None else oracle
    lines = ["robot,episode,object,unstable,oracle,observable_oracle,unseen_object_oracle"]
    for i in range(len(ds)):
        lines.append(f"{ds.meta['robot'][i][1:]},{ds.meta['episode'][i]},{ds.meta['object'][i]},{int(ds.labels[i])},"
                     f"{oracle[i]},{oracle[i]},{unseen[i]}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_the_unseen_object_oracle_is_joined_by_episode_and_scored_per_fold(tmp_path):
    ds = dataset()
    n = len(ds)
    ds.meta["robot"] = np.array([f"r{i % 2}" for i in range(n)], dtype=object)
    ds.meta["episode"] = np.arange(n) // 2
    # Right on every window but those of obj0 and obj1, where it says the opposite.
    wrong = np.isin(ds.meta["object"], ["obj0", "obj1"])
    unseen = np.where(ds.labels.astype(bool) != wrong, 0.75, 0.25)
    csv = _calibrate_csv(tmp_path / "unseen.csv", ds, unseen)
    got = cv.unseen_object_oracle(ds, csv)
    assert np.array_equal(got, unseen)
    # Rows in another order join the same (by robot and episode).
    lines = csv.read_text().splitlines()
    (tmp_path / "shuffled.csv").write_text("\n".join([lines[0], *reversed(lines[1:])]) + "\n")
    assert np.array_equal(cv.unseen_object_oracle(ds, tmp_path / "shuffled.csv"), unseen)

    r = cv.crossval(ds, small_cfg(split="objects", iterations=10), tmp_path / "cv", k=3, build_model=Builds(),
                    unseen_oracle=got)
    assert abs(r["unseen_object_oracle_accuracy"] - (1 - wrong.mean())) < 1e-12
    _, fold = _folds(ds, 3, 0)
    for f in r["folds"]:
        test = fold == f["fold"]
        assert abs(f["unseen_object_oracle_accuracy"] - (1 - wrong[test].mean())) < 1e-12
    gaps = [f["test"]["accuracy"] - f["unseen_object_oracle_accuracy"] for f in r["folds"]]
    assert r["minus_unseen_object_oracle"] == {"mean": np.mean(gaps), "min": min(gaps), "max": max(gaps)}
    md = (tmp_path / "cv" / "CROSSVAL.md").read_text()
    assert "unseen-object oracle" in md and f"{100 * r['unseen_object_oracle_accuracy']:.1f} %" in md
    # Without it, no such column (the folds reused: nothing trains again).
    again = Builds()
    plain = cv.crossval(ds, small_cfg(split="objects", iterations=10), tmp_path / "cv", k=3, build_model=again)
    assert again.calls == 0 and "unseen_object_oracle_accuracy" not in plain
    assert "unseen-object oracle" not in (tmp_path / "cv" / "CROSSVAL.md").read_text()


def test_an_unseen_oracle_csv_of_other_episodes_is_refused(tmp_path):
    ds = dataset()
    n = len(ds)
    ds.meta["robot"] = np.array(["r0"] * n, dtype=object)
    ds.meta["episode"] = np.arange(n)
    unseen = np.full(n, 0.5)
    other = ds.meta["oracle_p_unstable"].copy()
    other[7] = 0.55
    with pytest.raises(data.DatasetError, match="is of other episodes: 1 rows.*robot r0 episode 7"):
        cv.unseen_object_oracle(ds, _calibrate_csv(tmp_path / "other.csv", ds, unseen, oracle=other))
    short = _calibrate_csv(tmp_path / "short.csv", ds, unseen)
    short.write_text("\n".join(short.read_text().splitlines()[:-3]) + "\n")
    with pytest.raises(data.DatasetError, match="no row for 3 of the 360"):
        cv.unseen_object_oracle(ds, short)
    (tmp_path / "probe.csv").write_text("robot,episode,accuracy\n0,0,0.5\n")
    with pytest.raises(data.DatasetError, match="not calibrate's CSV"):
        cv.unseen_object_oracle(ds, tmp_path / "probe.csv")
    with pytest.raises(data.DatasetError, match="No such file"):
        cv.unseen_object_oracle(ds, tmp_path / "missing.csv")
    bad = _calibrate_csv(tmp_path / "bad.csv", ds, unseen)
    bad.write_text(bad.read_text().replace("\n0,3,", "\n0,three,", 1))
    with pytest.raises(data.DatasetError, match="malformed row"):
        cv.unseen_object_oracle(ds, bad)
