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
