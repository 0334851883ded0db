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
    # The lift step: the last second's mean force along z minus the first second's.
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
    return Dataset(root=Path("."), spec={}, info=info, inputs=inputs, masks=masks, labels=labels, splits=splits,
                   meta=meta)


def test_the_informative_modality_alone_and_all_together_score_the_rest_stay_at_chance():
    r = probe.probe(dataset(), splits=("random",))["splits"]["random"]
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
    result = probe.probe(ds, splits=("random",), seed=3)
    probe.write(result, tmp_path, command="temu-models probe --dataset D --out O --seed 3")
    md = (tmp_path / "PROBE.md").read_text()
    assert f"(sha256 `{'ab' * 32}`), seed 3." in md and "temu-models probe --dataset D --out O --seed 3" in md
    assert "| ft |" in md
    again = json.loads((tmp_path / "probe.json").read_text())
    assert again["dataset_hash"] == "ab" * 32 and again["seed"] == 3
