"""`temu-models` (or `python -m temu_models.cli`): train, evaluate, export, and
reproduce the shipped default model.

    temu-models train    --dataset D --config run.json --out RUN
    temu-models evaluate --dataset D --checkpoint RUN/checkpoint.pt [--split objects] [--part test]
        (the seeds' metrics, s^u/ρ^u, hide-one / hide-all-but-one ablations, PFS of image encoders)
    temu-models export   --dataset D --checkpoint RUN/checkpoint.pt --out model.onnx --name N --version V
    temu-models report   --dataset D --out models/reports/default [--iterations N]
    temu-models default  --dataset D --out models/default [--iterations N]
    temu-models onset    --dataset D --out models/onset [--iterations N] [--split objects] [--config run.json]
        (the slip-onset "slipping now" model on `--sliding` windows: `temu_models.onset`)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

from . import data as data_mod
from .config import ConfigError, ModelConfig, RunConfig, TrainConfig
from .metrics import evaluate


def default_run_config(iterations: int = 600) -> RunConfig:
    """The shipped model: the bottleneck transformer (R2 §4.2.2) on four
    inputs — tactile, main camera, F/T and proprio (joints + gripper width,
    measured force and force command: the seeds' gripper state and grasp
    force, so all five of their modalities) — leave-objects-out split, the
    seeds' recipe scaled to the dataset, with modality dropout 0.3 (train
    `modality_dropout`: a modality replaced by its dataset mean in 30 % of
    training windows). Chosen on the val part: without modality dropout the
    model leans on proprio (the gripper width names the object, which does
    not carry over to held-out objects) — val 79.1 %, test 72.8 %; with it,
    val 82.9 %, test 77.2 % (dataset 12efd8a8…).

    Tried on the remade default dataset (a5244075…; `temu-models train` with
    one torch thread each, val part = selection, test only reported), none
    adopted: this config val 84.4 % (best val loss 0.444, iteration 299) /
    test 81.7 %; aux_weight 1.0 val loss 0.518 (the per-modality heads
    overfit from iteration 50); OGM (R3) val 83.7 % / 0.463, test 80.5 %;
    pre-decision windows (`train.pre_decision_ms`) 500 ms val 84.0 % /
    0.497, test 81.7 %, and 1000 ms val 81.0 % / 0.449 (best at iteration
    99). The same config on the same data with two torch threads instead of
    one: val 79.8 %, test 74.0 % — run-to-run noise (~8 test points) larger
    than anything a variant moved, hence `temu-models default --restarts`."""
    model = ModelConfig(kind="bottleneck", modalities=["tactile", "rgb", "ft", "proprio"], embed_dim=64, d_model=64,
                        heads=4, layers=2, ff_dim=128, bottleneck_tokens=4, bottleneck_layers=2, aux_weight=0.1)
    train = TrainConfig(split="objects", seed=0, iterations=iterations, batch_size=200, lr=0.01,
                        step_at=iterations // 2, drs=True, drs_start=(2 * iterations) // 3, drs_sigma=0.5,
                        modality_dropout=0.3)
    return RunConfig(model=model, train=train)


def onset_run_config(iterations: int = 1000) -> RunConfig:
    """The slip-onset model's built-in default (used when `<out>/run.json` is absent): the default model's
    bottleneck transformer shrunk to the onset task's short windows — the two inputs `models/onset/spec.json`
    has (tactile, one 16×16 frame per timestep, and F/T), one per-modality layer and one bottleneck layer at
    width 32 (59k parameters) — so that a ~40k-window dataset trains in well under ten minutes on two free
    CPU cores: a batch of 128 costs ~0.23 s of one core (the 15 tactile frames' CNN is most of it), a val pass
    ~0.5 ms per window, so 1000 iterations (~6 epochs of 22k train windows) with a val pass every 100 take
    ~4-5 min plus ~1-2 min of loading, evaluation and export (3-4x that while a cargo build shares the cores).
    Positives (slipping now) are a few % of the windows: the loss is pos-weighted by
    n_neg/n_pos as always, and deferred re-sampling (square-root, sigma 0.5) from half way raises their share
    of a batch ~4× (4 % → 17 %). The leave-objects-out split, as the default model."""
    model = ModelConfig(kind="bottleneck", modalities=["tactile", "ft"], embed_dim=32, mlp_hidden=32, dropout=0.1,
                        d_model=32, heads=4, layers=1, ff_dim=64, bottleneck_tokens=4, bottleneck_layers=1,
                        aux_weight=0.1)
    train = TrainConfig(split="objects", seed=0, iterations=iterations, batch_size=128, lr=0.01,
                        step_at=(2 * iterations) // 3, drs=True, drs_start=iterations // 2, drs_sigma=0.5,
                        log_every=max(1, min(100, iterations // 10)))
    return RunConfig(model=model, train=train)


def with_iterations(cfg: RunConfig, iterations: int) -> RunConfig:
    """`cfg` run for `iterations` instead, `step_at` and `drs_start` scaled by the same factor so that the
    schedule keeps its shape (`log_every` capped at `iterations`)."""
    t = cfg.train
    if iterations < 1:
        raise ConfigError("--iterations must be at least 1")
    f = iterations / t.iterations
    t.step_at = max(1, round(t.step_at * f))
    t.drs_start = max(0, round(t.drs_start * f))
    t.log_every = max(1, min(t.log_every, iterations))
    t.iterations = iterations
    return cfg


def _load_checkpoint(path: Path, ds):
    from .models import model_for

    ck = torch.load(path, map_location="cpu", weights_only=True)
    cfg = RunConfig.from_dict(ck["config"])
    ds = ds.for_split(cfg.train.split)
    if ck.get("spec") is not None and ck["spec"] != ds.spec:
        raise ConfigError(f"{path}: the checkpoint was trained on another window spec than {ds.root}/spec.json")
    model = model_for(cfg.model, ds)
    model.load_state_dict(ck["model"])
    return model.eval(), cfg, ck, ds


def model_card(out: Path, *, cfg: RunConfig, ds, metrics: dict, val: dict, export_info: dict, command: str,
               seconds: float, latency_ms: float, restarts: list[dict] | None = None, chosen: dict | None = None) -> str:
    src = ds.info.get("archive_source", {})
    m = metrics
    lines = [
        "# TEMU default model: multimodal bottleneck transformer",
        "",
        "Predicts, from the window that ends where the stability phase starts, whether the grasp will slip or drop",
        "during the shake (R2 §4.2.2, Nagrani et al. attention bottlenecks, with per-modality auxiliary heads).",
        "",
        "## Data",
        f"- Simulator archive: seed {src.get('seed')}, {src.get('robots')} robot(s) × {src.get('episodes_per_robot')} episodes"
        " (PoseIt-sized), default simulator config.",
        f"- Dataset: `temu dataset build` with the seeds' window spec (spec id `{ds.info.get('spec_id')}`), split seed"
        f" {ds.info.get('seed')}; dataset sha256 `{ds.hash}`.",
        f"- Split: {cfg.train.split} (leave-objects-out); held-out objects: "
        + ", ".join(sorted(o for o, s in ds.info.get("objects", {}).items() if s == "test")) + ".",
        *_pre_decision_note(cfg, ds),
        "",
        "## Config",
        "```json",
        json.dumps(asdict(cfg), indent=2, sort_keys=True),
        "```",
        "",
        "## Metrics (test split)",
        "",
        "| split | n | loss | accuracy | precision | recall | F1 | Pred 1 | Pred 0 | TP | FP | TN | FN | observable oracle | full oracle |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in (("val", val), ("test", m)):
        oa = "—" if r.get("oracle_accuracy") is None else f"{100 * r['oracle_accuracy']:.1f} %"
        ob = "—" if r.get("observable_oracle_accuracy") is None else f"{100 * r['observable_oracle_accuracy']:.1f} %"
        lines.append(
            f"| {name} | {r['n']} | {r['loss']:.4f} | {100 * r['accuracy']:.1f} % | {r['precision']:.3f} | {r['recall']:.3f} |"
            f" {r['f1']:.3f} | {r['pred_1']} | {r['pred_0']} | {r['tp']} | {r['fp']} | {r['tn']} | {r['fn']} | {ob} | {oa} |"
        )
    lines += ["", "Observable oracle: the simulator's P(unstable) with friction and actual grip force redrawn from their"
              " priors in each rollout (what a model reading every sensor perfectly could know); full oracle: with the"
              " episode's own hidden physics."]
    if restarts and len(restarts) > 1:
        accs = [100 * r["test"]["accuracy"] for r in restarts]
        lines += ["", "### Restarts (run-to-run noise)", "",
                  f"{len(restarts)} seeds of the same config and data; the shipped one has the lowest val loss (test"
                  f" plays no part in the choice). Test accuracy over the restarts: {min(accs):.1f}–{max(accs):.1f} %"
                  f" (mean {sum(accs) / len(accs):.1f} %).", "",
                  "| train.seed | best iteration | val loss | val accuracy | test accuracy | shipped |",
                  "|---:|---:|---:|---:|---:|---|"]
        lines += [f"| {r['seed']} | {r['best_iteration']} | {r['val']['loss']:.4f} | {100 * r['val']['accuracy']:.1f} % |"
                  f" {100 * r['test']['accuracy']:.1f} % | {'yes' if r is chosen else ''} |" for r in restarts]
    lines += [
        "",
        f"ONNX Runtime vs PyTorch parity (batch 1 and 7): max |Δ| = {export_info['parity_max_abs']:.2e}.",
        f"Latency: {latency_ms:.2f} ms per window on one CPU thread (ONNX Runtime 1.31, batch 1, this machine).",
        f"Training took {seconds:.0f} s on CPU" + (f" ({len(restarts)} restarts)." if restarts and len(restarts) > 1 else "."),
        "",
    ]
    return _write_card(out, lines, command)


def _pre_decision_note(cfg: RunConfig, ds) -> list[str]:
    """The model card's line on the pre-decision training windows (none without them)."""
    if not ds.pre_decision_ns:
        return []
    part = ds.split(cfg.train.split, "train")
    kind = part.meta["kind"]
    n_dec, n_pre = int((kind == "decision").sum()), int((kind == "sliding").sum())
    return [f"- Training rows: the {n_dec} decision windows of the train part and {n_pre} pre-decision windows (the"
            f" `--sliding` windows ending less than {cfg.train.pre_decision_ms:g} ms before their episode's decision"
            " point, labelled with its outcome: `train.pre_decision_ms`); val and test are decision windows only."]


def _write_card(out: Path, lines: list[str], command: str) -> str:
    """Appends the reproduce block to a model card's lines and writes `out/MODEL_CARD.md`."""
    lines = lines + ["## Reproduce", "```sh", command, "```", ""]
    text = "\n".join(lines)
    (out / "MODEL_CARD.md").write_text(text)
    return text


def _latency_ms(onnx_path: Path, ds, names: list[str], runs: int = 300) -> float:
    """Mean ONNX Runtime latency of one window (batch 1) on one CPU thread —
    what the Rust inference service runs."""
    import numpy as np
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    feeds = {}
    for n in names:
        feeds[n] = np.ascontiguousarray(ds.inputs[n][:1])
        feeds[f"{n}_mask"] = np.ascontiguousarray(ds.masks[n][:1])
    for _ in range(30):
        sess.run(None, feeds)
    t = time.perf_counter()
    for _ in range(runs):
        sess.run(None, feeds)
    return (time.perf_counter() - t) / runs * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="temu-models")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train a model")
    t.add_argument("--dataset", required=True)
    t.add_argument("--config", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--resume", action="store_true")
    e = sub.add_parser("evaluate", help="the seeds' metrics and intrinsic metrics of a checkpoint on a split")
    e.add_argument("--dataset", required=True)
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--split", default=None)
    e.add_argument("--part", default="test")
    x = sub.add_parser("export", help="export a checkpoint to ONNX with metadata (parity-checked)")
    x.add_argument("--dataset", required=True)
    x.add_argument("--checkpoint", required=True)
    x.add_argument("--out", required=True)
    x.add_argument("--name", default="temu-model")
    x.add_argument("--version", default="0.1.0")
    r = sub.add_parser("report", help="the seeds' experiments: Markdown tables, PNG plots, rerun commands")
    r.add_argument("--dataset", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--iterations", type=int, default=600)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--only", action="append",
                   help="train only the experiment of this name (repeatable; the report keeps every finished run); "
                        "--only '' trains nothing and writes the report of the finished runs")
    pr = sub.add_parser("probe", help="per-modality information: logistic and boosted probes on simple features")
    pr.add_argument("--dataset", required=True)
    pr.add_argument("--out", required=True, help="folder for probe.json and PROBE.md")
    pr.add_argument("--seed", type=int, default=0)
    pr.add_argument("--folds", type=int, default=None,
                    help="leave-objects-out cross-validation over this many object folds (default 6; 0: none)")
    cv = sub.add_parser("crossval", help="leave-objects-out cross-validation of a run config over object folds")
    cv.add_argument("--dataset", required=True)
    cv.add_argument("--config", required=True, help="run config (train.split must be objects)")
    cv.add_argument("--out", required=True, help="folder for fold-<f>/ runs, crossval.json and CROSSVAL.md")
    cv.add_argument("--folds", type=int, default=6, help="object folds (default 6, the probe's)")
    cv.add_argument("--seed", type=int, default=0, help="seed of the deal of objects into folds (the probe's: 0)")
    cv.add_argument("--unseen-oracle", default=None, metavar="CSV",
                    help="the simulator's `calibrate` CSV of the archive's episodes (`calibrate EPISODES CONFIG CSV "
                         "--seed S`): also score the observable oracle of an unseen object per fold")
    cv.add_argument("--no-val", action="store_true",
                    help="no val part: every fold but the test one trains, for the config's train.iterations, and the "
                         "last state is scored (no model selection)")
    d = sub.add_parser("default", help="train, evaluate, export the shipped default model and write its card")
    d.add_argument("--dataset", required=True)
    d.add_argument("--out", default="models/default")
    d.add_argument("--iterations", type=int, default=600)
    d.add_argument("--restarts", type=int, default=3,
                   help="train this many seeds (train.seed, +1, …) and ship the one with the lowest val loss")
    o = sub.add_parser("onset", help="train, evaluate, export the slip-onset model and write its card")
    o.add_argument("--dataset", required=True, help="a `temu dataset build --sliding` folder with the onset spec")
    o.add_argument("--out", default="models/onset")
    o.add_argument("--config", default=None,
                   help="run config JSON (default: OUT/run.json if it exists, else the built-in default)")
    o.add_argument("--iterations", type=int, default=None,
                   help="override train.iterations (step_at, drs_start scaled with it)")
    o.add_argument("--split", choices=("random", "objects", "poses"), default=None, help="override train.split")
    o.add_argument("--after-ms", type=float, default=1000.0,
                   help="windows up to this long after the onset are positives; later ones are excluded")
    o.add_argument("--labels", choices=("onset_window", "slip_state"), default="onset_window",
                   help="onset_window: the second after the episode's onset is positive; slip_state: the simulator's "
                        "slip state at each window's end (needs a dataset with `slipping`)")
    o.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    try:
        return _run(a)
    except (ConfigError, data_mod.DatasetError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def _run(a) -> int:
    from .train import train

    if a.cmd == "onset":
        return _onset(a)
    if a.cmd == "train":
        cfg = RunConfig.load(a.config)
        ds = data_mod.load_for(a.dataset, cfg)
        res = train(ds.for_split(cfg.train.split), cfg, Path(a.out), resume=a.resume)
        print(f"trained: best val loss {res.best_val:.4f}; checkpoint {res.checkpoint}")
        return 0
    if a.cmd == "default":
        return _default(a)
    if a.cmd == "crossval":
        from .crossval import crossval, markdown

        from .crossval import unseen_object_oracle

        cfg = RunConfig.load(a.config)
        ds = data_mod.load_for(a.dataset, cfg)
        unseen = None
        if a.unseen_oracle:
            unseen = unseen_object_oracle(ds, a.unseen_oracle)
        command = (f"temu-models crossval --dataset {a.dataset} --config {a.config} --out {a.out}"
                   + (f" --folds {a.folds}" if a.folds != 6 else "") + (f" --seed {a.seed}" if a.seed else "")
                   + (f" --unseen-oracle {a.unseen_oracle}" if a.unseen_oracle else "") + (" --no-val" if a.no_val else ""))
        result = crossval(ds, cfg, Path(a.out), k=a.folds, seed=a.seed, progress=True, command=command,
                          unseen_oracle=unseen, val=not a.no_val)
        print(markdown(result))
        return 0
    # Scores, exports, the report and the probes are on the decision windows.
    ds = data_mod.load(a.dataset)
    if a.cmd == "evaluate":
        from .analysis import ablations, confidence_and_rho, pixel_fidelity
        from . import IMAGE_INPUTS

        model, cfg, _, ds = _load_checkpoint(Path(a.checkpoint), ds)
        train_part = ds.split(cfg.train.split, "train")
        part = ds.split(a.split or cfg.train.split, a.part)
        out = {
            "metrics": evaluate(model, part),
            "modality_confidence": confidence_and_rho(model, part),
            # Dataset means of the training split: what a deployed model imputes.
            "ablations": ablations(model, part, train_part.means()),
            "pfs": [pixel_fidelity(model, part, m) for m in model.modalities if m in IMAGE_INPUTS],
        }
        print(json.dumps(out, indent=2))
        return 0
    if a.cmd == "export":
        from .export import export

        model, cfg, _, ds = _load_checkpoint(Path(a.checkpoint), ds)
        test = ds.split(cfg.train.split, "test")
        info = export(model, test, a.out, name=a.name, version=a.version, metrics=evaluate(model, test),
                      run_config=asdict(cfg))
        print(json.dumps(info))
        return 0
    if a.cmd == "report":
        from .report import run_report

        cmd = f"temu-models report --dataset {a.dataset} --out {a.out} --iterations {a.iterations} --seed {a.seed}"
        print(run_report(ds, Path(a.out), iterations=a.iterations, seed=a.seed, only=a.only, command=cmd))
        return 0
    if a.cmd == "probe":
        from . import probe

        folds = probe.OBJECT_FOLDS if a.folds is None else a.folds
        if folds < 0 or folds == 1:
            raise ConfigError(f"--folds: 0 (no cross-validation) or at least 2, not {folds}")
        try:
            result = probe.probe(ds, seed=a.seed, folds=folds)
        except ValueError as err:  # more folds than objects, or windows without objects
            raise ConfigError(f"--folds: {err}") from err
        command = f"temu-models probe --dataset {a.dataset} --out {a.out} --seed {a.seed}"
        probe.write(result, Path(a.out), command=command + ("" if a.folds is None else f" --folds {a.folds}"))
        print(probe.markdown(result))
        return 0
    return 1


def _default(a) -> int:
    """`temu-models default`: train `--restarts` seeds of the default config, keep the one with the lowest val
    loss (test is only reported), evaluate, export it and write its card with every restart's figures."""
    import shutil
    from dataclasses import replace

    from .export import export
    from .train import train

    if a.restarts < 1:
        raise ConfigError("--restarts must be at least 1")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    base = default_run_config(a.iterations)
    ds = data_mod.load_for(a.dataset, base).for_split(base.train.split)
    test = ds.split(base.train.split, "test")
    val = ds.split(base.train.split, "val")
    tried = []
    t0 = time.time()
    for k in range(a.restarts):
        cfg_k = replace(base, train=replace(base.train, seed=base.train.seed + k))
        run_dir = out / "restarts" / f"seed-{cfg_k.train.seed}"
        res = train(ds, cfg_k, run_dir)
        model = res.model.eval()
        m_val, m_test = evaluate(model, val), evaluate(model, test)
        best_it = min((e for e in res.history if "val_loss" in e), key=lambda e: e["val_loss"])["iter"]
        tried.append({"seed": cfg_k.train.seed, "cfg": cfg_k, "model": model, "val": m_val, "test": m_test,
                      "best_iteration": best_it, "dir": run_dir})
        print(f"default: seed {cfg_k.train.seed}: val loss {m_val['loss']:.4f} accuracy {100 * m_val['accuracy']:.1f} %"
              f" (test {100 * m_test['accuracy']:.1f} %)", flush=True)
    seconds = time.time() - t0
    chosen = min(tried, key=lambda r: r["val"]["loss"])
    cfg, model, m_val, m_test = chosen["cfg"], chosen["model"], chosen["val"], chosen["test"]
    if (out / "run").exists():
        shutil.rmtree(out / "run")
    shutil.copytree(chosen["dir"], out / "run")
    shutil.rmtree(out / "restarts")  # every restart's figures are in restarts.json and the card
    (out / "restarts.json").write_text(json.dumps(
        [{"seed": r["seed"], "chosen": r is chosen, "best_iteration": r["best_iteration"], "val": r["val"],
          "test": r["test"]} for r in tried], indent=1, default=float) + "\n")
    (out / "run.json").write_text(json.dumps(asdict(cfg), indent=2, sort_keys=True) + "\n")
    info = export(model, test, out / "temu-default.onnx", name="temu-default-bottleneck", version="1.0.0",
                  metrics={"test": m_test, "val": m_val}, run_config=asdict(cfg))
    latency = _latency_ms(out / "temu-default.onnx", test, list(model.modalities))
    command = (
        "temu sim --episodes 1840 --seed 0 --out ARCHIVE\n"
        f"temu dataset build --archive ARCHIVE --out DATASET --seed 0{' --sliding' if ds.pre_decision_ns else ''}\n"
        f"temu-models default --dataset DATASET --out {a.out} --iterations {a.iterations} --restarts {a.restarts}"
    )
    print(model_card(out, cfg=cfg, ds=ds, metrics=m_test, val=m_val, export_info=info, command=command,
                     seconds=seconds, latency_ms=latency, restarts=tried, chosen=chosen))
    return 0


# ----------------------------------------------------------------------------- the slip-onset model


def _onset_counts(ds, rows) -> dict:
    """Windows, positives and episodes (stable / unstable) of the `rows` (a boolean mask) of an onset dataset."""
    from .onset import _episode_labels

    ep_label = _episode_labels(ds)[rows]
    key = [f"{r}\x00{e}" for r, e in zip(ds.meta["robot"][rows], ds.meta["episode"][rows])]
    return {"windows": int(rows.sum()), "positives": int((ds.labels[rows] > 0.5).sum()),
            "episodes_unstable": len({k for k, y in zip(key, ep_label) if y > 0.5}),
            "episodes_stable": len({k for k, y in zip(key, ep_label) if y <= 0.5})}


def _window_spacing_ms(ds) -> float | None:
    """Median gap between consecutive windows of one episode (ms): the offline latency's resolution."""
    import numpy as np

    if len(ds) < 2:
        return None
    robot = np.unique(ds.meta["robot"].astype(str), return_inverse=True)[1]
    ep = ds.meta["episode"].astype(np.int64)
    end = ds.meta["end_ns"].astype(np.int64)
    o = np.lexsort((end, ep, robot))
    same = (robot[o][1:] == robot[o][:-1]) & (ep[o][1:] == ep[o][:-1])
    gaps = np.diff(end[o])[same]
    return float(np.median(gaps) / 1e6) if len(gaps) else None


def _fmt(v, pct: bool = False, digits: int = 3) -> str:
    if v is None:
        return "—"
    return f"{100 * v:.1f} %" if pct else f"{v:.{digits}f}"


def onset_model_card(out: Path, *, cfg: RunConfig, ds, metrics: dict, command: str) -> str:
    """`OUT/MODEL_CARD.md` of the slip-onset model."""
    from .onset import HELD_PHASES

    src = ds.info.get("archive_source", {})
    m = metrics
    after_ms = m["after_ns"] / 1e6
    thr = m["threshold"]
    lines = [
        "# TEMU slip-onset model (\"slipping now\")",
        "",
        "Says, at each tactile frame, whether the held object is slipping **now**: from the window of the last",
        f"{ds.spec['timesteps']} × {ds.spec['timestep_ns'] / 1e6:.1f} ms = {ds.spec['timesteps'] * ds.spec['timestep_ns'] / 1e9:.2f} s"
        f" of {' and '.join(cfg.model.modalities)} ending at that frame, p = sigmoid(`slip_logit`). The service"
        f" alerts when p ≥ `temu.alert_threshold` = **{thr['thr']:.6f}** (metadata `temu.task` = `onset`).",
        "It is the second task beside the default predictive model (which foresees, once per episode at the start",
        "of the shake, whether the grasp will fail); this one detects the failure as it happens.",
        "",
        "## Labels",
    ]
    if m.get("label_rule") == "slip_state":
        gap_ms = m["gap_ns"] / 1e6
        lines += [
            "Rule `slip_state`: the simulator's own slip state. A window's last instant is t = `end_ns` − 1; the dataset's",
            "`slipping` / `since_slip_ns` columns say whether the object slips in the hand at t (from the archive's",
            f"`slip_state` events: gross slip at the contact, stick–slip included); G = {gap_ms:.0f} ms.",
            "",
            "| window | label |",
            "|---|---|",
            "| slipping at t (any episode, any phase) | 1 (slipping now) |",
            "| not slipping, the latest slip ended less than G before t | excluded (it just stopped) |",
            "| otherwise | 0 |",
            "",
            "o (below) is the episode's `slip_onset_ns`: the first slip of the stability phase of an unstable episode.",
            "",
        ]
    else:
        lines += [
            f"Rule `onset_window`. A window's last instant is t = `end_ns` − 1; o = the episode's simulated `slip_onset_ns` (start of gross",
            f"slip in the stability phase of an unstable episode); A = {after_ms:.0f} ms.",
            "",
            "| window | label |",
            "|---|---|",
            "| o known, 0 ≤ t − o < A, phase `stability` | 1 (slipping now) |",
            "| o known, t − o ≥ A (slipping for long, or dropped) | excluded |",
            "| o known, 0 ≤ t − o < A, phase after `stability` (retract/release) | excluded |",
            "| unstable episode without a known onset | excluded |",
            "| stable episodes everywhere; unstable episodes before o | 0 |",
            "",
        ]
    lines += [
        "## Data",
        f"- Simulator archive: seed {src.get('seed')}, {src.get('robots')} robot(s) × {src.get('episodes_per_robot')} episodes.",
        f"- Dataset: `temu dataset build --sliding` with `models/onset/spec.json` (spec id `{ds.info.get('spec_id')}`),"
        f" split seed {ds.info.get('seed')}; only `sliding` windows; dataset sha256 `{ds.hash}`.",
        (f"- Windows are {_fmt(m['window_spacing_ms'], digits=1)} ms apart within an episode (`--stride {ds.info.get('stride')}`),"
         f" and every frame within ±{int(ds.info.get('dense_near_onset_ns') or 0) // 1_000_000} ms of a slip onset"
         " (`--dense-near-onset-ms`): the offline latency's resolution is one frame."
         if ds.info.get("dense_near_onset_ns") else
         f"- Windows are {_fmt(m['window_spacing_ms'], digits=1)} ms apart within an episode (the offline latency's resolution)."),
        f"- Split: {cfg.train.split}.",
        "",
        "| part | windows | positives | stable episodes | unstable episodes |",
        "|---|---:|---:|---:|---:|",
    ]
    for part in ("train", "val", "test"):
        c = m["data"][part]
        lines.append(f"| {part} | {c['windows']} | {c['positives']} | {c['episodes_stable']} | {c['episodes_unstable']} |")
    lines += [
        "",
        f"Excluded windows (not trained or scored at window level): {m['data']['excluded']}.",
        "",
        "## Config",
        "```json",
        json.dumps(asdict(cfg), indent=2, sort_keys=True),
        "```",
        "",
        "## Threshold",
        f"{thr['thr']:.6f}, chosen on the val split: {thr['rule']}. Val at it: detection"
        f" {_fmt(thr['val_detection_rate'], True)}, false alarms {_fmt(thr['val_false_alarm_rate'], True)}"
        f" (bound met: {'yes' if thr['constraint_met'] else 'NO — fallback'}; val grid points tied:"
        f" {thr['tied_range'][0]:.6f}–{thr['tied_range'][1]:.6f}).",
        "",
        "## Window-level metrics (at the threshold)",
        "",
        "| part | n | positives | AUROC | AP | accuracy | precision | recall | F1 | TP | FP | TN | FN |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for part in ("val", "test"):
        r = m[part]["windows"]
        lines.append(f"| {part} | {r['n']} | {r['positives']} | {_fmt(r['auroc'])} | {_fmt(r['average_precision'])} |"
                     f" {100 * r['accuracy']:.2f} % | {r['precision']:.3f} | {r['recall']:.3f} | {r['f1']:.3f} |"
                     f" {r['tp']} | {r['fp']} | {r['tn']} | {r['fn']} |")
    lines += [
        "",
        "## Event metrics per episode (at the threshold)",
        "",
        f"Unstable episode: detected when a window with t in [o, o + {after_ms:.0f} ms) in `stability` has p ≥ thr;"
        " latency = t of the first such window − o; early = an alarm before o while held. Stable episode: false alarm"
        f" = an alarm in {' or '.join(f'`{h}`' for h in HELD_PHASES)} (the object held up).",
        "",
        "| part | unstable | detected | detection | latency p50 | p90 | p99 | mean | early alarms | stable | false alarms | false-alarm rate |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for part in ("val", "test"):
        e = m[part]["events"]
        la = e["latency_ms"]
        lines.append(f"| {part} | {e['episodes']['unstable']} | {e['detected']} | {_fmt(e['detection_rate'], True)} |"
                     f" {_fmt(la['p50'], digits=0)} ms | {_fmt(la['p90'], digits=0)} ms | {_fmt(la['p99'], digits=0)} ms |"
                     f" {_fmt(la['mean'], digits=0)} ms | {e['early']} ({_fmt(e['early_alarm_rate'], True)}) |"
                     f" {e['episodes']['stable']} | {e['false_alarms']} | {_fmt(e['false_alarm_rate'], True)} |")
    lines += [
        "",
        f"ONNX Runtime vs PyTorch parity (batch 1 and 7): max |Δ| = {m['parity_max_abs']:.2e}.",
        f"Inference: {m['inference_ms']:.2f} ms per window on one CPU thread (ONNX Runtime, batch 1, the training machine).",
        f"Training took {m['train_seconds']:.0f} s on {cfg.train.device}.",
        "",
        "## Limitations",
        "- Ground truth is the simulator's (`slip_onset_ns` from the hidden physics); nothing here is measured on a",
        "  real robot, and the label rule's A and the phase gates are choices, not physics.",
        "- The latency above is offline, in sensor time, quantised to the window spacing: the time from the",
        "  simulated onset to the first window that ends after it and alarms. The live latency (the wait for",
        "  the window's last F/T reading, transport, batching, inference) is what the pipeline measures.",
        "- The threshold is tuned for ≤ 5 % episode-level false alarms on the val split; the test rates above are",
        "  what it gives on held-out data. Outside the held phases the model is not scored and may alarm.",
        "",
    ]
    return _write_card(out, lines, command)


def _onset(a) -> int:
    """`temu-models onset`: onset labels on the `sliding` windows, train, threshold on val, metrics on test,
    ONNX export (`temu.task` = onset, `temu.alert_threshold`), `run.json`, `metrics.json`, `MODEL_CARD.md`."""
    from .export import export, format_threshold
    from .metrics import predict
    from .onset import DEFAULT_GAP_NS, choose_threshold, event_metrics, onset_dataset, onset_labels, sigmoid, window_metrics
    from .train import train

    out = Path(a.out)
    after_ns = int(round(a.after_ms * 1e6))
    if after_ns < 1:
        raise ConfigError("--after-ms must be positive")
    cfg_path = Path(a.config) if a.config else out / "run.json"
    if a.config or cfg_path.is_file():
        cfg = RunConfig.load(cfg_path)
        source = str(cfg_path)
        if a.iterations is not None:
            cfg = with_iterations(cfg, a.iterations)
    else:
        cfg = onset_run_config(a.iterations if a.iterations is not None else 1000)
        source = "built-in default (temu_models.cli.onset_run_config)"
    if a.split:
        cfg.train.split = a.split
    cfg.train.validate(cfg.model.modalities)
    cfg.model.validate()  # before the (large) dataset is read

    full = data_mod.load(a.dataset, kinds=("sliding",))
    _, keep = onset_labels(full, after_ns, rule=a.labels)
    excluded = int((~keep).sum())
    ds = onset_dataset(full, after_ns, rule=a.labels)
    del full
    rule = cfg.train.split
    ds = ds.for_split(rule)
    if rule not in ds.splits:
        raise data_mod.DatasetError(f"{ds.root}: no split rule {rule!r}")
    for p in ("train", "val", "test"):
        if not (ds.splits[rule] == p).any():
            raise data_mod.DatasetError(f"{ds.root}: split {rule!r} has no {p} windows for the onset task")
    if not (ds.labels[ds.splits[rule] == "train"] > 0.5).any():
        raise data_mod.DatasetError(f"{ds.root}: split {rule!r} has no positive (slipping) train windows")

    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps(asdict(cfg), indent=2, sort_keys=True) + "\n")
    print(f"onset: {len(ds)} windows ({int((ds.labels > 0.5).sum())} positive, {excluded} excluded); config from {source}",
          file=sys.stderr)
    t0 = time.time()
    res = train(ds, cfg, out / "run", progress=not a.no_progress)
    seconds = time.time() - t0
    model = res.model.eval()
    # The parts are copies of the windows: made after training, which holds its own.
    parts = {p: ds.split(rule, p) for p in ("val", "test")}
    logits = {p: predict(model, parts[p])[0] for p in ("val", "test")}
    prob = {p: sigmoid(logits[p]) for p in logits}
    thr, choice = choose_threshold(parts["val"], prob["val"], after_ns)
    thr = float(format_threshold(thr))  # exactly what the metadata says
    metrics: dict = {
        "task": "onset",
        "after_ns": after_ns,
        "label_rule": a.labels,
        "gap_ns": DEFAULT_GAP_NS,
        "threshold": choice,
        "split": rule,
        "data": {**{p: _onset_counts(ds, ds.splits[rule] == p) for p in ("train", "val", "test")}, "excluded": excluded},
        "window_spacing_ms": _window_spacing_ms(ds),
        "train_seconds": seconds,
        "best_val_loss": res.best_val,
        "config_source": source,
    }
    for p in ("val", "test"):
        metrics[p] = {"windows": window_metrics(parts[p].labels, logits[p], thr),
                      "events": event_metrics(parts[p], prob[p], thr, after_ns)}
    onnx_path = out / "temu-onset.onnx"
    info = export(model, ds, onnx_path, name="temu-onset-bottleneck", version="0.1.0",
                  metrics={k: metrics[k] for k in ("task", "after_ns", "threshold", "val", "test")},
                  run_config=asdict(cfg), task="onset", alert_threshold=thr)
    metrics["parity_max_abs"] = info["parity_max_abs"]
    metrics["inference_ms"] = _latency_ms(onnx_path, parts["test"], list(model.modalities))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    stride = ds.info.get("stride")
    dense_ms = int(ds.info.get("dense_near_onset_ns") or 0) // 1_000_000
    src = ds.info.get("archive_source", {})
    command = (
        f"temu sim --episodes {src.get('episodes_per_robot', 'E')} --robots {src.get('robots', 1)} --seed "
        f"{src.get('seed', 0)} --out ARCHIVE\n"
        f"temu dataset build --archive ARCHIVE --spec models/onset/spec.json --out DATASET --sliding"
        f"{f' --stride {stride}' if stride and stride > 1 else ''}"
        f"{f' --dense-near-onset-ms {dense_ms}' if dense_ms else ''}"
        f"{' --slip-state' if a.labels == 'slip_state' else ''} --seed {ds.info.get('seed', 0)}\n"
        f"temu-models onset --dataset DATASET --out {a.out}"
        + (f" --iterations {a.iterations}" if a.iterations is not None else "")
        + (f" --split {a.split}" if a.split else "")
        + (f" --after-ms {a.after_ms:g}" if after_ns != 1_000_000_000 else "")
        + (f" --labels {a.labels}" if a.labels != "onset_window" else "")
    )
    text = onset_model_card(out, cfg=cfg, ds=ds, metrics=metrics, command=command)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
