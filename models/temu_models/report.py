"""`temu-models report`: the seeds' experiments on one dataset, as Markdown
tables in the seeds' layout, PNG plots, and the exact commands to rerun.

Experiments (each trained on the random and the leave-objects-out split):
R2 Table 1's rows (unimodal baselines, concatenation fusion through LSTM,
GRU, unidirectional and 6-layer variants), R3 Table 5's modifications
(balanced projections; DRS off; OGM) and the proposal's vanilla and
bottleneck transformers. Plots: ρ per modality during training without and
with OGM, training loss with and without DRS, the PFS insertion curves and a
GradCAM example.

Resumable run by run: each finished run leaves `runs/<split>/<name>/result.json` (its metrics, history and
analyses, with the dataset hash and config it came from); a rerun into the same folder reuses every result
whose dataset and config still match and trains only the rest, so a CPU report (hours) survives being stopped.
A run stopped in the middle (its `checkpoint.pt`, written every `train.log_every` iterations, of the same dataset
and config) continues from its last checkpoint — with the result it would have had uninterrupted
(`train(..., resume=True)`; on the same machine and torch thread count, which training depends on) — so a
6-layer run of 1,200 iterations on CPU need not fit in one sitting.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from .analysis import ablations, confidence_and_rho, gradcam, pixel_fidelity
from .config import ConfigError, ModelConfig, RunConfig, TrainConfig
from .data import Dataset
from .metrics import evaluate

TRI = ["tactile", "rgb", "ft"]
NOTES = "NOTES.md"  # OUT/NOTES.md, when present, goes into REPORT.md as it is
PROJ = {"tactile": 128, "rgb": 128, "ft": 32}


def experiments() -> list[tuple[str, ModelConfig, dict]]:
    """(row name, model config, train overrides)."""
    rnn = lambda mods, **kw: ModelConfig(kind="rnn_fusion", modalities=mods, **kw)  # noqa: E731
    return [
        ("Tactile Only (CNN + MLP)", ModelConfig(kind="pool_mlp", modalities=["tactile"]), {}),
        ("RGB Only (CNN + MLP)", ModelConfig(kind="pool_mlp", modalities=["rgb"]), {}),
        ("F/T Only (LSTM)", rnn(["ft"]), {}),
        ("Joint State Only (LSTM)", rnn(["proprio"]), {}),
        ("Tactile + RGB (LSTM)", rnn(["tactile", "rgb"]), {}),
        ("Tactile + F/T (LSTM)", rnn(["tactile", "ft"]), {}),
        ("Tactile + RGB + F/T (LSTM)", rnn(TRI), {}),
        ("Tactile + RGB + F/T + GF (LSTM)", rnn(TRI + ["proprio"]), {}),
        ("Tactile + RGB + F/T (GRU)", rnn(TRI, rnn="gru"), {}),
        ("Tactile + RGB + F/T (Unidirectional LSTM)", rnn(TRI, bidirectional=False), {}),
        ("Tactile + RGB + F/T (6 layer LSTM)", rnn(TRI, rnn_layers=6), {"iterations_scale": 2}),
        ("+ balanced projections (R3 mod. 1)", rnn(TRI, projections=PROJ), {}),
        ("+ balanced projections, DRS off", rnn(TRI, projections=PROJ), {"drs": False}),
        ("+ balanced projections + OGM", rnn(TRI, projections=PROJ), {"ogm": True}),
        ("Vanilla multimodal transformer", ModelConfig(kind="transformer", modalities=TRI + ["proprio"], embed_dim=64), {}),
        ("Multimodal bottleneck transformer", ModelConfig(kind="bottleneck", modalities=TRI + ["proprio"], embed_dim=64), {}),
    ]


def _train_cfg(iterations: int, split: str, seed: int, **over) -> TrainConfig:
    """The seeds' recipe at `iterations` (times `iterations_scale`: the seeds train 6 layers twice as long)."""
    over = dict(over)
    iterations *= int(over.pop("iterations_scale", 1))
    base = TrainConfig(split=split, seed=seed, iterations=iterations, step_at=max(1, iterations // 2),
                       drs_start=max(1, (2 * iterations) // 3))
    return replace(base, **over)


def dynamics(history: list[dict], k: int = 50) -> dict:
    """How a run trained, read off its history (`train.py`'s records): the mean training slip loss over its first
    and last `k` iterations (a quarter of the run when it is shorter than 4k) and their ratio — ≥ 0.95 is a run
    whose loss stayed where it started, i.e. did not learn; the mean spread of the batch's slip logits over the
    last `k` (`logit_std`: near 0 is a constant predictor); the mean gradient norm over the first `k` iterations
    into the modality branches (root of the sum of squares over the modalities), the fusion block and the slip
    head (`grad`). Figures a history does not have (runs logged before they were recorded) are None."""
    stage1 = [h for h in history if h.get("stage", 1) == 1]
    if not stage1:
        return {}
    k = max(1, min(k, len(stage1) // 4 or 1))
    first = float(np.mean([h["slip_loss"] for h in stage1[:k]]))
    last = float(np.mean([h["slip_loss"] for h in stage1[-k:]]))
    out: dict = {"k": k, "first_loss": first, "last_loss": last, "ratio": last / first if first > 0 else None,
                 "logit_std": None, "grad_branches": None, "grad_fusion": None, "grad_head": None}
    if all("logit_std" in h for h in stage1[-k:]):
        out["logit_std"] = float(np.mean([h["logit_std"] for h in stage1[-k:]]))
    if all("grad" in h for h in stage1[:k]):
        g = [h["grad"] for h in stage1[:k]]
        out["grad_branches"] = float(np.mean([np.sqrt(sum(v * v for n, v in x.items() if n not in ("fusion", "head")))
                                              for x in g]))
        out["grad_fusion"] = float(np.mean([x["fusion"] for x in g]))
        out["grad_head"] = float(np.mean([x["head"] for x in g]))
    return out


DYNAMICS_HEADER = ("| split | Methods | slip loss, first 50 it. | slip loss, last 50 it. | last / first | logit spread, last 50 it. | "
                   "grad → encoders, first 50 it. | grad → fusion | grad → head | |\n"
                   "|---|---|---:|---:|---:|---:|---:|---:|---:|---|")


def _dynamics_row(split: str, name: str, d: dict) -> str:
    if not d:  # a history without a first-stage record: nothing to read
        return f"| {split} | {name} | — | — | — | — | — | — | — | |"
    f = lambda v, fmt: "—" if v is None else format(v, fmt)  # noqa: E731
    verdict = "did not learn" if d.get("ratio") is not None and d["ratio"] >= 0.95 else ""
    return (f"| {split} | {name} | {d['first_loss']:.3f} | {d['last_loss']:.3f} | {f(d['ratio'], '.2f')} | "
            f"{f(d['logit_std'], '.3f')} | {f(d['grad_branches'], '.2e')} | {f(d['grad_fusion'], '.2e')} | "
            f"{f(d['grad_head'], '.2e')} | {verdict} |")


def _row(name: str, r: dict, rho: dict | None) -> str:
    rho_s = " ".join(f"{m}:{v['rho']:.2f}" for m, v in (rho or {}).items())
    oa = "—" if r.get("oracle_accuracy") is None else f"{100 * r['oracle_accuracy']:.1f}"
    ob = "—" if r.get("observable_oracle_accuracy") is None else f"{100 * r['observable_oracle_accuracy']:.1f}"
    return (f"| {name} | {r['loss']:.4f} | {100 * r['accuracy']:.2f} | {r['precision']:.3f} | {r['recall']:.3f} | "
            f"{r['f1']:.3f} | {r['pred_1']} | {r['pred_0']} | {r['tp']} | {r['fp']} | {r['tn']} | {r['fn']} | {ob} | {oa} | "
            f"{rho_s} |")


HEADER = ("| Methods | Loss↓ | Accuracy (%)↑ | Precision↑ | Recall↑ | F1↑ | Pred 1 | Pred 0 | TP | FP | TN | FN | "
          "observable oracle (%) | full oracle (%) | ρ per modality |\n"
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")


def _cached(run_dir: Path, ds: Dataset, cfg: RunConfig) -> dict | None:
    """A finished run's result from an earlier report into the same folder, if it is for this dataset and config."""
    path = run_dir / "result.json"
    if not path.is_file():
        return None
    try:
        r = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if r.get("dataset_hash") != ds.hash or not same_config(r.get("config"), cfg):
        return None
    return r


def _resume_point(run_dir: Path, ds: Dataset, cfg: RunConfig) -> int | None:
    """The iteration an unfinished run in `run_dir` stopped at (its last checkpoint: a report killed in the middle
    of a run), when that checkpoint is this dataset's and this config's — the run then continues from there
    instead of starting over; None when there is nothing to continue (no checkpoint, an unreadable one, or one of
    another dataset or config, which the new run replaces)."""
    from .config import ConfigError
    from .train import CHECKPOINT, _check_resume, _flat

    path = run_dir / CHECKPOINT
    if not path.is_file():
        return None
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        _check_resume(ck, ds, cfg, path)
        # `--resume` lets the iteration count change; a report's run continues only with the very same config.
        if _flat(ck.get("config", {})) != _flat(asdict(cfg)):
            raise ConfigError(f"{path} is of another config (another iteration count)")
    except ConfigError as e:
        print(f"report: {path}: not continued, trained again ({e})", flush=True)
        return None
    except Exception as e:  # noqa: BLE001 — a damaged checkpoint (killed while written) is trained again
        print(f"report: {path}: unreadable, trained again ({e})", flush=True)
        return None
    return int(ck["iteration"])


def same_config(stored, cfg: RunConfig) -> bool:
    """Whether a finished run's stored config is `cfg`. A key the configs gained after the run was written matches
    when `cfg` has it at its default (the run trained as that default does), so adding an option does not make
    every finished run stale; any other difference, or a key `cfg` no longer has, does."""
    now = json.loads(json.dumps(asdict(cfg)))
    defaults = json.loads(json.dumps(asdict(RunConfig())))
    if not isinstance(stored, dict) or set(stored) != set(now):
        return False
    for section, values in now.items():
        old = stored[section]
        if not isinstance(old, dict) or set(old) - set(values):
            return False
        for key, value in values.items():
            if old.get(key, defaults[section][key]) != value:
                return False
    return True


def _save_result(run_dir: Path, ds: Dataset, run: dict, history: list) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "result.json.tmp"
    tmp.write_text(json.dumps({**run, "dataset_hash": ds.hash, "history": history}, indent=1, default=float))
    tmp.replace(run_dir / "result.json")


def _plots(out: Path, histories: dict[str, list], pfs_rows: list[dict], cam: tuple | None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []

    def series(h, key):
        xs = [e["iter"] for e in h if key in e]
        return xs, [e[key] for e in h if key in e]

    for title, a, b, key, fname in (
        ("ρ per modality: without / with OGM", "+ balanced projections (R3 mod. 1)", "+ balanced projections + OGM", "rho", "rho_ogm.png"),
        ("training loss: with / without DRS", "+ balanced projections (R3 mod. 1)", "+ balanced projections, DRS off", "loss", "loss_drs.png"),
    ):
        if a not in histories or b not in histories:
            continue
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for name, style in ((a, "-"), (b, "--")):
            h = histories[name]
            if key == "rho":
                xs = [e["iter"] for e in h if "rho" in e]
                rhos = [e["rho"] for e in h if "rho" in e]
                if rhos:
                    for m in rhos[0]:
                        ax.plot(xs, [r[m] for r in rhos], style, label=f"{m} ({'OGM' if 'OGM' in name else 'no OGM'})")
            else:
                xs, ys = series(h, "loss")
                ax.plot(xs, ys, style, label=name)
        ax.set_title(title)
        ax.set_xlabel("iteration")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        files.append(fname)
    if pfs_rows:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for p in pfs_rows:
            ax.plot(p["curve_k"], p["curve_mean"], label=f"{p['model']} / {p['modality']} (PFS {p['pfs']:.3f})")
        ax.set_xlabel("fraction of pixels restored (GradCAM order)")
        ax.set_ylabel("confidence")
        ax.set_title("insertion curves")
        ax.legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out / "pfs_insertion.png", dpi=110)
        plt.close(fig)
        files.append("pfs_insertion.png")
    if cam is not None:
        image, sal, label = cam
        fig, axes = plt.subplots(1, 2, figsize=(6, 3))
        axes[0].imshow(np.clip(image, 0, 1))
        axes[0].set_title(f"tactile, last timestep (label {label})")
        axes[1].imshow(sal, cmap="inferno")
        axes[1].set_title("GradCAM")
        for a in axes:
            a.axis("off")
        fig.tight_layout()
        fig.savefig(out / "gradcam_example.png", dpi=110)
        plt.close(fig)
        files.append("gradcam_example.png")
    return files


def run_report(ds: Dataset, out: Path, *, iterations: int = 600, seed: int = 0, splits=("random", "objects"),
               only: list[str] | None = None, command: str = "",
               exps: list[tuple[str, ModelConfig, dict]] | None = None) -> Path:
    """Trains every experiment on every split and writes `out/REPORT.md` + PNGs + `results.json`."""
    from .train import train

    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"dataset": str(ds.root), "dataset_hash": ds.hash, "seed": seed, "iterations": iterations, "runs": []}
    histories: dict[str, list] = {}
    pfs_rows: list[dict] = []
    cam = None
    tables = {s: [] for s in splits}
    dyn_rows: list[str] = []
    exps = list(exps if exps is not None else experiments())
    if only is not None:
        only = [n for n in only if n]  # `--only ''`: train nothing, write the report of the finished runs
    unknown = sorted(set(only or ()) - {e[0] for e in exps})
    if unknown:
        raise ConfigError(f"--only: no experiment named {', '.join(map(repr, unknown))} "
                          f"(the names: {', '.join(e[0] for e in exps)})")
    # `only`: train only these; every other experiment's finished run is still in the report (a report with
    # `only` never drops rows finished before). Runs neither finished nor named are listed as not run yet.
    pending: list[str] = []
    root_ds = ds
    for split in splits:
        # The split's own normalisation (its training windows' statistics), as each model embeds it.
        ds = root_ds.for_split(split)
        train_part, test = ds.split(split, "train"), ds.split(split, "test")
        for name, mcfg, over in exps:
            if any(m not in ds.inputs for m in mcfg.modalities):
                continue
            cfg = RunConfig(model=mcfg, train=_train_cfg(iterations, split, seed, **over))
            run_dir = out / "runs" / split / name.replace(" ", "_").replace("/", "-")
            done = _cached(run_dir, ds, cfg)
            if done is not None:
                history = done.pop("history")
                done.pop("dataset_hash")
                tables[split].append(_row(name, done["test"], done["rho"]))
                dyn_rows.append(_dynamics_row(split, name, dynamics(history)))
                if split == "random":
                    histories[name] = history
                pfs_rows += done.get("pfs", [])
                if cam is None and (run_dir / "cam.npz").is_file():
                    z = np.load(run_dir / "cam.npz")
                    cam = (z["img"], z["sal"], int(z["label"]))
                results["runs"].append(done)
                print(f"report: {split} / {name}: reused {run_dir / 'result.json'}", flush=True)
                continue
            if only is not None and name not in only:
                pending.append(f"{split} / {name}")
                continue
            t0 = time.time()
            resumed = _resume_point(run_dir, ds, cfg)
            if resumed is not None:
                print(f"report: {split} / {name}: continuing from iteration {resumed} of {cfg.train.iterations}", flush=True)
            res = train(ds, cfg, run_dir, progress=False, resume=resumed is not None)
            model = res.model.eval()
            metrics = evaluate(model, test)
            rho = confidence_and_rho(model, test) if len(mcfg.modalities) > 1 else None
            tables[split].append(_row(name, metrics, rho))
            dyn_rows.append(_dynamics_row(split, name, dynamics(res.history)))
            run = {"split": split, "name": name, "config": asdict(cfg), "test": metrics, "rho": rho,
                   "seconds": time.time() - t0}
            if resumed is not None:
                run["resumed_at_iteration"] = resumed  # `seconds` counts from there
            if split == "random":
                histories[name] = res.history
            if name == "Multimodal bottleneck transformer":
                run["ablations"] = ablations(model, test, train_part.means())
                for m in ("tactile", "rgb"):
                    if m in model.modalities:
                        p = pixel_fidelity(model, test, m, n=16)
                        p["model"] = f"bottleneck ({split})"
                        pfs_rows.append(p)
                        run.setdefault("pfs", []).append(p)
                if cam is None and "tactile" in model.modalities:
                    i = int(np.flatnonzero(test.labels == 1)[0]) if (test.labels == 1).any() else 0
                    w = {m: torch.from_numpy(test.inputs[m][i : i + 1].copy()) for m in model.modalities}
                    mk = {m: torch.from_numpy(test.masks[m][i : i + 1].copy()) for m in model.modalities}
                    sal = gradcam(model, w, mk, "tactile")
                    img = test.inputs["tactile"][i, -1, -3:].transpose(1, 2, 0) + 0.5
                    cam = (img, sal[-1], int(test.labels[i]))
                    np.savez(run_dir / "cam.npz", img=cam[0], sal=cam[1], label=cam[2])
            _save_result(run_dir, ds, run, res.history)
            results["runs"].append(run)
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    plots = _plots(out, histories, pfs_rows, cam)
    lines = ["# TEMU report: the seeds' experiments on a simulator dataset", "",
             f"Dataset `{ds.root}` (sha256 `{ds.hash}`), seed {seed}, {iterations} iterations per run "
             "(the seeds' recipe otherwise: SGD 0.9 / wd 0.01 / lr 0.01, step ×0.1 at half, DRS σ 0.5 from 2/3).", ""]
    if pending:
        lines += [f"**Not run yet ({len(pending)} of {len(pending) + len(results['runs'])}):** " + "; ".join(pending) +
                  ". The same command without `--only` runs them (finished runs are reused).", ""]
    notes = out / NOTES
    if notes.is_file():  # findings kept by hand beside the generated report (the runs do not write them)
        lines += [f"## Notes (kept by hand in [`{NOTES}`]({NOTES}))", "", notes.read_text().strip(), ""]
    for split in splits:
        lines += [f"## Split: {split} (test part)", "", HEADER, *tables[split], ""]
    for run in results["runs"]:
        if "ablations" in run:
            lines += [f"## Hide-one / hide-all-but-one ({run['split']}, bottleneck)", "",
                      "| setting | accuracy (%) | F1 |", "|---|---:|---:|"]
            lines += [f"| {r['setting']} | {100 * r['accuracy']:.2f} | {r['f1']:.3f} |" for r in run["ablations"]]
            lines.append("")
        for p in run.get("pfs", []):
            lines.append(f"PFS ({run['split']}, {p['modality']}): {p['pfs']:.3f} (random ordering {p['pfs_random']:.3f}).")
    if dyn_rows:
        lines += ["", "## Training dynamics", "",
                  "How each run trained, from its `runs/<split>/<name>/history.json` (`report.dynamics`): a run whose "
                  "training slip loss ends where it started (last / first ≥ 0.95) did not learn, whatever its test "
                  "accuracy; a logit spread near 0 is a constant predictor; the gradient norms are the mean over the "
                  "first 50 iterations (a quarter of a shorter run) of what reaches each part (— where the history predates their logging).", "",
                  DYNAMICS_HEADER, *dyn_rows]
    lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    lines += ["", "## Rerun", "", "```sh", command or "temu-models report --dataset D --out OUT", "```", ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    return path
