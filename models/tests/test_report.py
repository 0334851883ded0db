"""`report` runs its experiments end to end and writes the tables, plots and rerun command."""

import json

import numpy as np

import pytest

from temu_models.report import dynamics, experiments, run_report
from test_analysis import image_dataset


NAMES = ["+ balanced projections (R3 mod. 1)", "+ balanced projections, DRS off", "+ balanced projections + OGM"]


def tiny_r3():
    """A 40-window image dataset (tactile + ft) and the report's three R3 rows shrunk to it."""
    ds = image_dataset(n=40)
    ds.splits = {r: np.array(["train"] * 24 + ["val"] * 8 + ["test"] * 8) for r in ("random", "objects")}
    ds.info["inputs"]["ft"] = [3, 4, 6]
    exps = []
    for n, m, over in experiments():
        if n in NAMES:
            m.modalities, m.projections, m.rnn_hidden, m.embed_dim = ["tactile", "ft"], {"tactile": 8, "ft": 4}, 8, 8
            exps.append((n, m, over))
    return ds, exps


def test_report_writes_tables_plots_and_the_rerun_command(tmp_path):
    ds, exps = tiny_r3()
    (tmp_path / "NOTES.md").write_text("Why the LSTM rows do not learn: kept by hand.\n")
    path = run_report(ds, tmp_path, iterations=4, splits=("random",), command="temu-models report X", exps=exps)
    text = path.read_text()
    assert "| Methods | Loss↓ | Accuracy (%)↑" in text and "temu-models report X" in text
    assert "Why the LSTM rows do not learn: kept by hand." in text  # the hand-kept notes survive a regeneration
    results = json.loads((tmp_path / "results.json").read_text())
    assert len(results["runs"]) == 3 and all(r["test"]["n"] == 8 for r in results["runs"])
    assert (tmp_path / "loss_drs.png").is_file() and (tmp_path / "rho_ogm.png").is_file()
    # every run gets a training-dynamics row, from its own history
    dyn = text[text.index("## Training dynamics"):]
    assert all(f"| random | {n} |" in dyn for n in NAMES)


def _history(losses, grad=True):
    out = []
    for i, v in enumerate(losses):
        h = {"iter": i, "stage": 1, "slip_loss": v, "logit_std": 0.5 * i}
        if grad:
            h["grad"] = {"tactile": 3.0, "ft": 4.0, "fusion": 0.5, "head": 0.25}
        out.append(h)
    return out


def test_training_dynamics_tell_a_run_that_did_not_learn_from_one_that_did():
    flat = dynamics(_history([0.86] * 600))
    assert flat["ratio"] == pytest.approx(1.0) and flat["k"] == 50
    assert flat["grad_branches"] == pytest.approx(5.0) and flat["grad_fusion"] == 0.5 and flat["grad_head"] == 0.25
    assert flat["logit_std"] == pytest.approx(0.5 * np.mean(range(550, 600)))
    fell = dynamics(_history(list(np.linspace(0.86, 0.2, 600))))
    assert fell["ratio"] < 0.4 and fell["first_loss"] == pytest.approx(np.mean(np.linspace(0.86, 0.2, 600)[:50]))
    # a short run: a quarter of it; a history from before the gradients were logged: no gradient figures
    short = dynamics(_history([0.8, 0.8, 0.4, 0.4, 0.2, 0.2, 0.1, 0.1], grad=False))
    assert short["k"] == 2 and short["ratio"] == pytest.approx(0.125) and short["grad_branches"] is None
    # the fine-tune stage of two-stage training (the head alone) is not the run's learning
    two = _history([0.8] * 8) + [{**h, "stage": 2, "slip_loss": 0.1} for h in _history([0.1] * 8)]
    assert dynamics(two)["ratio"] == pytest.approx(1.0)


def test_a_stopped_report_resumes_run_by_run(tmp_path, capsys):
    """A rerun into the same folder reuses every finished run whose dataset and config match, and trains the
    rest; a changed config is trained again."""
    ds = image_dataset(n=40)
    ds.splits = {r: np.array(["train"] * 24 + ["val"] * 8 + ["test"] * 8) for r in ("random", "objects")}
    ds.info["inputs"]["ft"] = [3, 4, 6]
    exps = []
    for n, m, over in experiments():
        if n in ("Tactile Only (CNN + MLP)", "+ balanced projections (R3 mod. 1)"):
            m.modalities = ["tactile"] if "Only" in n else ["tactile", "ft"]
            if m.projections:
                m.projections = {"tactile": 8, "ft": 4}
            m.rnn_hidden = 8
            m.embed_dim = 8
            exps.append((n, m, over))
    # The first run was "stopped" after its first experiment.
    run_report(ds, tmp_path, iterations=4, splits=("random",), exps=exps[:1])
    first = json.loads((tmp_path / "results.json").read_text())["runs"][0]
    capsys.readouterr()
    run_report(ds, tmp_path, iterations=4, splits=("random",), exps=exps)
    out = capsys.readouterr().out
    assert out.count("reused") == 1 and exps[0][0] in out
    runs = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert len(runs) == 2 and runs[0]["test"] == first["test"] and runs[0]["seconds"] == first["seconds"]
    # Another iteration count is another config: nothing is reused.
    capsys.readouterr()
    run_report(ds, tmp_path, iterations=5, splits=("random",), exps=exps[:1])
    assert "reused" not in capsys.readouterr().out


def test_a_finished_run_from_before_an_option_existed_is_reused_while_the_option_is_at_its_default():
    from dataclasses import asdict, replace

    from temu_models.config import RunConfig, TrainConfig
    from temu_models.report import same_config

    cfg = RunConfig(train=TrainConfig(split="objects", iterations=600))
    stored = json.loads(json.dumps(asdict(cfg)))
    assert same_config(stored, cfg)
    del stored["train"]["pre_decision_ms"]  # written before the option existed
    assert same_config(stored, cfg)
    assert not same_config(stored, replace(cfg, train=replace(cfg.train, pre_decision_ms=250.0)))
    assert not same_config(stored, replace(cfg, train=replace(cfg.train, iterations=300)))
    stored["train"]["retired_option"] = 1  # a key the configs no longer have
    assert not same_config(stored, cfg)
    assert not same_config(None, cfg)


def test_a_report_stopped_in_the_middle_of_a_run_continues_it_from_its_last_checkpoint(tmp_path, capsys, monkeypatch):
    """A report killed while training (here: interrupted at its second validation, after the first checkpoint)
    continues that run from the checkpoint on the next start and ends with exactly the result of a report that
    never stopped; a checkpoint of another config is trained again from the start."""
    import pytest

    from temu_models import train as train_mod

    ds = image_dataset(n=40)
    ds.splits = {r: np.array(["train"] * 24 + ["val"] * 8 + ["test"] * 8) for r in ("random", "objects")}
    ds.info["inputs"]["ft"] = [3, 4, 6]
    exps = []
    for n, m, over in experiments():
        if n == "Tactile Only (CNN + MLP)":
            m.rnn_hidden = 8
            m.embed_dim = 8
            exps.append((n, m, {**over, "log_every": 3}))
    whole = run_report(ds, tmp_path / "whole", iterations=12, splits=("random",), exps=exps)
    want = json.loads((whole.parent / "results.json").read_text())["runs"][0]

    real, calls = train_mod._validate, []

    def stop_at_the_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the report is stopped between two checkpoints
        return real(*a, **k)

    monkeypatch.setattr(train_mod, "_validate", stop_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        run_report(ds, tmp_path / "stopped", iterations=12, splits=("random",), exps=exps)
    monkeypatch.setattr(train_mod, "_validate", real)
    run_dir = next((tmp_path / "stopped" / "runs" / "random").iterdir())
    assert (run_dir / "checkpoint.pt").is_file() and not (run_dir / "result.json").exists()
    capsys.readouterr()
    calls.clear()

    def count(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(train_mod, "_validate", count)
    run_report(ds, tmp_path / "stopped", iterations=12, splits=("random",), exps=exps)
    monkeypatch.setattr(train_mod, "_validate", real)
    assert "continuing from iteration 3 of 12" in capsys.readouterr().out
    assert len(calls) == 3, "validated at 6, 9 and 12 only: the first 3 iterations were not trained again"
    got = json.loads((tmp_path / "stopped" / "results.json").read_text())["runs"][0]
    assert got["resumed_at_iteration"] == 3 and "resumed_at_iteration" not in want
    assert got["test"] == want["test"] and got["config"] == want["config"]
    assert [h["loss"] for h in json.loads((run_dir / "history.json").read_text())] == \
        [h["loss"] for h in json.loads((whole.parent / "runs" / "random" / run_dir.name / "history.json").read_text())]
    # The checkpoint of a 12-iteration run is not continued by a 13-iteration report, although its derived
    # schedule (step_at 6, drs_start 8) is the same and `--resume` would allow it: another config.
    (run_dir / "result.json").unlink()
    capsys.readouterr()
    run_report(ds, tmp_path / "stopped", iterations=13, splits=("random",), exps=exps)
    out = capsys.readouterr().out
    assert "not continued, trained again" in out and "continuing" not in out


def test_a_history_without_first_stage_records_gets_an_empty_row_not_an_error():
    from temu_models.report import _dynamics_row

    assert dynamics([]) == {} and _dynamics_row("random", "x", dynamics([])).startswith("| random | x | — |")


def test_only_trains_the_named_runs_and_the_report_keeps_every_finished_one(tmp_path, capsys):
    from temu_models.config import ConfigError

    ds, exps = tiny_r3()
    kw = dict(iterations=4, splits=("random",), exps=exps)
    text = run_report(ds, tmp_path, only=[NAMES[0]], **kw).read_text()
    assert f"| {NAMES[0]} |" in text and f"| {NAMES[1]} |" not in text
    assert f"**Not run yet (2 of 3):** random / {NAMES[1]}; random / {NAMES[2]}." in text
    run_report(ds, tmp_path, only=[NAMES[2]], **kw)
    text = run_report(ds, tmp_path, only=[""], **kw).read_text()  # `--only ''`: train nothing, report what is done
    out = capsys.readouterr().out
    assert f"random / {NAMES[0]}: reused" in out and f"random / {NAMES[2]}: reused" in out
    assert f"| {NAMES[0]} |" in text and f"| {NAMES[2]} |" in text and f"| {NAMES[1]} |" not in text
    assert f"**Not run yet (1 of 3):** random / {NAMES[1]}." in text
    assert not (tmp_path / "runs" / "random" / NAMES[1].replace(" ", "_")).exists()
    with pytest.raises(ConfigError, match="no experiment named 'nope'"):
        run_report(ds, tmp_path, only=["nope"], **kw)
