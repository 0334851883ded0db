"""`temu-models default` on a real (small) simulator dataset: restarts, the choice by val loss, the card."""

import json
import os
import subprocess
import sys
from pathlib import Path

import onnxruntime as ort

from sim_data import built_dataset


def test_the_default_command_ships_the_restart_with_the_lowest_val_loss_and_states_every_one(tmp_path):
    ds, out = built_dataset(tmp_path, seed=5), tmp_path / "model"
    r = subprocess.run([sys.executable, "-m", "temu_models.cli", "default", "--dataset", str(ds), "--out", str(out),
                        "--iterations", "2", "--restarts", "2"], capture_output=True, text=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    restarts = json.loads((out / "restarts.json").read_text())
    assert [x["seed"] for x in restarts] == [0, 1]
    chosen = [x for x in restarts if x["chosen"]]
    assert len(chosen) == 1 and chosen[0]["val"]["loss"] == min(x["val"]["loss"] for x in restarts)
    run = json.loads((out / "run.json").read_text())
    assert run["train"]["seed"] == chosen[0]["seed"], "run.json is the shipped restart's config"
    assert (out / "run" / "history.json").is_file() and not (out / "restarts").exists()
    # The exported model is the chosen restart: its embedded metrics (losses included) are that restart's.
    meta = ort.InferenceSession(str(out / "temu-default.onnx"), providers=["CPUExecutionProvider"]).get_modelmeta()
    embedded = json.loads(meta.custom_metadata_map["temu.test_metrics"])
    assert embedded["val"] == chosen[0]["val"] and embedded["test"] == chosen[0]["test"]
    card = (out / "MODEL_CARD.md").read_text()
    assert "### Restarts (run-to-run noise)" in card and card.count("| yes |") == 1
    assert "--restarts 2" in card
