"""`temu-models probe` finds the information where it is and only there: on a dataset whose label lives in one
feature of one modality, that modality's probes score high and the others stay at chance."""

import json
from pathlib import Path

import numpy as np

from temu_models import probe
from temu_models.data import Dataset

T = 4


def dataset(n=600, seed=0) -> Dataset:
    rng = np.random.default_rng(seed)
    labels = (rng.random(n) < 0.4).astype(np.float32)
    ft = rng.normal(size=(n, T, 5, 6)).astype(np.float32)
    # The window's step: the last second's mean force along z minus the first second's.
    ft[:, -1, :, 2] += np.where(labels == 1, 2.0, -2.0)[:, None]
    proprio = rng.normal(size=(n, T, 15)).astype(np.float32)
    rgb = rng.random((n, T, 3, 6, 8), dtype=np.float32)
    tactile = rng.random((n, T, 3, 8, 8), dtype=np.float32) * 0.02
    inputs = {"tactile": tactile, "rgb": rgb, "ft": ft, "proprio": proprio}
    masks = {k: np.ones((n, T), np.float32) for k in inputs}
    part = np.where(np.arange(n) % 5 == 0, "test", "train")
    splits = {r: part for r in ("random", "objects", "poses")}
    oracle = np.array([0.9 if y else 0.1 for y in labels], dtype=object)
    meta = {"oracle_p_unstable": oracle, "observable_oracle_p_unstable": oracle}
    info = {"inputs": {k: list(v.shape[1:]) for k, v in inputs.items()}}
    return Dataset(root=Path("."), spec={"timestep_ns": 1_000_000_000}, info=info, inputs=inputs, masks=masks,
                   labels=labels, splits=splits, meta=meta)


def test_the_informative_modality_alone_and_all_together_score_the_rest_stay_at_chance():
    r = probe.probe(dataset(), splits=("random",), folds=0)["splits"]["random"]
    acc = r["accuracy"]
    mods = {"gripper", "ft", "joints", "rgb", "tactile"}
    assert set(acc) == mods | {"all"} | {f"all but {m}" for m in mods}
    for model in ("logistic", "boosted"):
        assert acc["ft"][model] > 0.95, acc["ft"]
        assert acc["all"][model] > 0.9, acc["all"]
        for m in mods - {"ft"}:
            assert acc[m][model] < r["majority"] + 0.1, (m, model, acc[m])
            # Hiding an uninformative modality costs nothing; hiding the informative one leaves chance.
            assert acc[f"all but {m}"][model] > 0.9, (m, model, acc[f"all but {m}"])
        assert acc["all but ft"][model] < r["majority"] + 0.1, (model, acc["all but ft"])
    assert r["oracle_accuracy"] == 1.0 and r["observable_oracle_accuracy"] == 1.0
    md = probe.markdown({"splits": {"random": r}})
    assert "| ft |" in md and "| all but ft |" in md and "observable oracle" in md


def test_probe_md_names_the_dataset_and_the_command_that_reruns_it(tmp_path):
    ds = dataset()
    ds.hash = "ab" * 32
    result = probe.probe(ds, splits=("random",), seed=3, folds=0)
    probe.write(result, tmp_path, command="temu-models probe --dataset D --out O --seed 3")
    md = (tmp_path / "PROBE.md").read_text()
    assert f"(sha256 `{'ab' * 32}`), seed 3." in md and "temu-models probe --dataset D --out O --seed 3" in md
    assert "| ft |" in md
    again = json.loads((tmp_path / "probe.json").read_text())
    assert again["dataset_hash"] == "ab" * 32 and again["seed"] == 3


def objects_dataset(n_objects=10, per_object=60, seed=0) -> Dataset:
    """The informative-ft dataset with an object per window: `per_object` windows of each of `n_objects` objects."""
    ds = dataset(n=n_objects * per_object, seed=seed)
    ds.meta["object"] = np.array([f"obj{i % n_objects:02d}" for i in range(len(ds))], dtype=object)
    return ds


def test_object_folds_hold_out_every_object_once_and_find_the_information():
    ds = objects_dataset()
    cv = probe.object_folds(ds, k=4, seed=1)
    # Every object in exactly one fold, the folds' sizes differ by at most one object, every window scored once.
    held = [o for f in cv["folds"] for o in f["objects"]]
    assert sorted(held) == sorted(set(ds.meta["object"])) and len(held) == 10
    assert sorted(len(f["objects"]) for f in cv["folds"]) == [2, 2, 3, 3]
    assert sum(f["n"] for f in cv["folds"]) == cv["n"] == len(ds)
    acc = cv["accuracy"]
    for model in ("logistic", "boosted"):
        assert acc["ft"][model]["pooled"] > 0.95 and acc["all"][model]["pooled"] > 0.9, (model, acc["all"])
        assert acc["rgb"][model]["pooled"] < cv["majority"] + 0.1, (model, acc["rgb"])
        assert acc["all but ft"][model]["pooled"] < cv["majority"] + 0.1, (model, acc["all but ft"])
        pooled = np.dot([f["accuracy"]["ft"][model] for f in cv["folds"]], [f["n"] for f in cv["folds"]]) / len(ds)
        assert abs(acc["ft"][model]["pooled"] - pooled) < 1e-12
    assert cv["observable_oracle_accuracy"] == 1.0
    gap = cv["all_minus_observable_oracle"]["boosted"]
    assert gap["min"] <= gap["mean"] <= gap["max"] <= 0.0
    # The same seed deals the same folds; another seed deals others.
    assert probe.fold_of_objects(ds.meta["object"], 4, 1) == probe.fold_of_objects(ds.meta["object"], 4, 1)
    assert probe.fold_of_objects(ds.meta["object"], 4, 1) != probe.fold_of_objects(ds.meta["object"], 4, 2)
    md = probe.folds_markdown(cv)
    assert "## Leave-objects-out, 4 folds of the objects" in md and "| all but ft |" in md and "obj00" in md


def test_object_folds_refuse_more_folds_than_objects():
    ds = objects_dataset(n_objects=3)
    for k in (1, 4):
        try:
            probe.object_folds(ds, k=k)
        except ValueError as err:
            assert "k must be in 2..3" in str(err)
        else:
            raise AssertionError(f"k={k} accepted for 3 objects")


def test_probe_runs_the_object_folds_unless_told_not_to():
    ds = objects_dataset()
    with_folds = probe.probe(ds, splits=("random",), folds=3)
    assert with_folds["object_folds"]["k"] == 3 and "## Leave-objects-out, 3 folds" in probe.markdown(with_folds)
    without = probe.probe(ds, splits=("random",), folds=0)
    assert "object_folds" not in without and "Leave-objects-out" not in probe.markdown(without)


def episodes_dataset(n_objects=10, per_object=60, seed=0) -> Dataset:
    """`objects_dataset` with a robot and an episode per window (one decision window per episode)."""
    ds = objects_dataset(n_objects, per_object, seed)
    ds.meta["robot"] = np.array([f"r{i % 2}" for i in range(len(ds))], dtype=object)
    ds.meta["episode"] = np.arange(len(ds)) // 2
    return ds


def test_the_learning_curve_fits_on_shares_of_each_folds_training_episodes():
    ds = episodes_dataset()
    lc = probe.learning_curve(ds, fractions=(1.0, 0.05), k=4, seed=1)
    assert [r["fraction"] for r in lc["curve"]] == [0.05, 1.0] and lc["n"] == len(ds)
    small, full = lc["curve"]
    # The whole share is `all` fitted on every training window; a twentieth of the episodes trains on a twentieth
    # of the windows, and scores less.
    every = probe.with_hidden(ds, {}, {}, k=4, seed=1)["sets"][0]
    assert every["set"] == "all" and every["accuracy"] == full["accuracy"]
    assert full["accuracy"]["boosted"] > small["accuracy"]["boosted"], lc
    assert full["mean_train_windows"] == len(ds) * 3 / 4
    assert abs(small["mean_train_windows"] - full["mean_train_windows"] / 20) <= 2
    for bad in ((0.0, 1.0), (0.5, 1.5), ()):
        try:
            probe.learning_curve(ds, fractions=bad, k=4)
        except ValueError as err:
            assert "fractions" in str(err)
        else:
            raise AssertionError(f"fractions {bad} accepted")


def test_the_object_curve_keeps_every_episode_of_a_share_of_each_folds_training_objects():
    ds = episodes_dataset()  # 10 objects of 60 windows; k = 4 leaves 7 or 8 training objects per fold
    lc = probe.learning_curve(ds, fractions=(0.3, 1.0), k=4, seed=1, by="objects")
    assert lc["by"] == "objects" and [r["fraction"] for r in lc["curve"]] == [0.3, 1.0]
    some, full = lc["curve"]
    # Whole objects: the windows are 60 per kept object, and the whole share is `all` on every training window.
    assert some["mean_train_windows"] == 60 * some["mean_train_objects"] and 2 <= some["mean_train_objects"] <= 3
    assert full["mean_train_windows"] == len(ds) * 3 / 4 and full["mean_train_objects"] == 10 * 3 / 4
    assert full["accuracy"] == probe.learning_curve(ds, fractions=(1.0,), k=4, seed=1)["curve"][0]["accuracy"]
    try:
        probe.learning_curve(ds, fractions=(1.0,), k=4, by="robots")
    except ValueError as err:
        assert "episodes or objects" in str(err)
    else:
        raise AssertionError("by='robots' accepted")


def test_a_hidden_truth_the_sensors_lack_closes_the_gap_and_a_useless_one_does_not():
    ds = episodes_dataset(seed=3)
    # The sensors say nothing: ft's informative step removed (another draw of the same noise).
    ds.inputs["ft"] = np.random.default_rng(9).normal(size=ds.inputs["ft"].shape).astype(np.float32)
    rng = np.random.default_rng(4)
    hidden = {"truth": ds.labels + rng.normal(scale=0.1, size=len(ds)), "noise": rng.normal(size=len(ds))}
    r = probe.with_hidden(ds, hidden, {"+ truth": ["truth"], "+ noise": ["noise"]}, k=4, seed=0)
    acc = {s["set"]: s["accuracy"] for s in r["sets"]}
    assert list(acc) == ["all", "+ truth", "+ noise"] and r["observable_oracle_accuracy"] == 1.0
    majority = max(ds.labels.mean(), 1 - ds.labels.mean())
    for model in ("logistic", "boosted"):
        assert acc["all"][model] < majority + 0.1 and acc["+ noise"][model] < majority + 0.1, (model, acc)
        assert acc["+ truth"][model] > 0.95, (model, acc)
    try:
        probe.with_hidden(ds, hidden, {"+ friction": ["friction"]}, k=4)
    except ValueError as err:
        assert "no values for friction" in str(err)
    else:
        raise AssertionError("a set of a missing column accepted")


def test_numeric_features_columns_are_the_named_ones():
    ds = dataset(n=20)
    nf = probe.numeric_features(ds)
    assert nf["gripper"].shape[1] == len(probe.GRIPPER_COLUMNS) and nf["ft"].shape[1] == len(probe.FT_COLUMNS)
    p, f = ds.inputs["proprio"], ds.inputs["ft"]
    # No normalisation in this spec: the raw values. Gripper force is proprio channel 13; the window's step along z is
    # the last timestep's mean Fz minus the first's.
    assert np.allclose(nf["gripper"][:, probe.GRIPPER_COLUMNS.index("force")], p[:, -1, 13])
    step = f[:, -1, :, 2].mean(axis=1) - f[:, 0, :, 2].mean(axis=1)
    assert np.allclose(nf["ft"][:, probe.FT_COLUMNS.index("step Fz")], step, atol=1e-5)


def test_the_lift_step_reads_the_force_two_seconds_after_the_gripper_closes_against_at_its_closing():
    import pytest

    from temu_models.data import DatasetError

    n, t = 6, 8
    ds = dataset(n=n)
    rng = np.random.default_rng(3)
    ft = rng.normal(size=(n, t, 5, 6)).astype(np.float32)
    proprio = np.zeros((n, t, 15), np.float32)
    closing = np.array([1, 2, 0, 3, 1, 5])
    for i, c in enumerate(closing):
        proprio[i, c:, 13] = 20.0  # measured grip force once closed
    proprio[2, :, 13] = 0.5  # row 2: never reaches CLOSED_N (1 N): its first present F/T second stands in
    masks = {"ft": np.ones((n, t), np.float32), "proprio": np.ones((n, t), np.float32)}
    masks["ft"][4, 0] = 0.0  # row 4: F/T starts later (still before the closing)
    masks["ft"][5, 7:] = 0.0  # row 5: the window's F/T ends at 6, one second after the closing
    masks["ft"][0, 3] = 0.0  # row 0: a gap where the lift would be read: the present second before it
    masks["proprio"][3, 3] = 0.0  # row 3: no proprio at the first closed step: the next present one is the closing
    ft[~(masks["ft"] > 0)] = 0.0
    lifted = Dataset(**{**ds.__dict__, "inputs": {"ft": ft, "proprio": proprio}, "masks": masks,
                        "info": {"inputs": {"ft": list(ft.shape[1:]), "proprio": list(proprio.shape[1:])}}})
    lift = probe.lift_step(lifted)
    means = ft[..., :3].mean(axis=2)
    want = {0: (1, 2), 1: (2, 4), 2: (0, 2), 3: (4, 6), 4: (1, 3), 5: (5, 6)}
    for i, (a, b) in want.items():
        assert np.allclose(lift[i], means[i, b] - means[i, a], atol=1e-6), i
    nf = probe.numeric_features(lifted)["ft"]
    assert np.allclose(nf[:, [probe.FT_COLUMNS.index(f"lift {c}") for c in ("Fx", "Fy", "Fz")]], lift)
    # Half-second timesteps: four of them.
    half = Dataset(**{**lifted.__dict__, "spec": {"timestep_ns": 500_000_000}})
    assert np.allclose(probe.lift_step(half)[0], means[0, 5] - means[0, 1], atol=1e-6)
    with pytest.raises(DatasetError, match="timestep_ns"):
        probe.lift_step(Dataset(**{**lifted.__dict__, "spec": {}}))
