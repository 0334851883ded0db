"""Live = offline: score the same episodes offline (dataset builder + ONNX Runtime) and through the live pipeline
(replay → window → infer → metrics), and explain every difference.

    python models/tools/live_vs_offline.py --archive A --live OUT/episodes.jsonl --model M.onnx --out WORK

`--live` is the `temu metrics --episodes` file of a run that replayed archive A (`temu demo --replay A` writes
it beside its summary). Offline, the archive's decision windows are built with the model's own spec
(`temu model spec`, normalisation included) and scored by ONNX Runtime; live, the decision-point p is the one
the metrics service matched to the same episode. Episodes are joined by (robot, episode). Printed and written
to WORK/live_vs_offline.{json,md}: both accuracies on the joined episodes with 95 % Wilson intervals, both
oracles', the live alert rates on stable and unstable episodes with the alerted unstable ones' lead times (slip
onset − first alert; with the default policy armed in pose these are positive by construction — the alert comes
before the shake — and what they measure is how long before), |Δp| between the two scores, and each episode
whose decision differs or that only one side scored, with the reason that can be read off.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from model_scoring import data, model_dataset, onnx_p  # noqa: E402


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def offline_scores(archive: Path, model: Path, work: Path, temu: str) -> tuple[dict, "data.Dataset"]:
    """(robot, episode) → offline p, from the archive's decision windows built with the model's spec."""
    ds = model_dataset(archive, model, work, temu, sliding=False)
    p = onnx_p(model, ds)
    return {(str(r), int(e)): float(q) for r, e, q in zip(ds.meta["robot"], ds.meta["episode"], p)}, ds


def compare(archive: Path, live_path: Path, model: Path, work: Path, temu: str, threshold: float = 0.5) -> dict:
    offline, ds = offline_scores(archive, model, work, temu)
    label = {(str(r), int(e)): bool(y) for r, e, y in zip(ds.meta["robot"], ds.meta["episode"], ds.labels)}
    oracle = {(str(r), int(e)): o for r, e, o in zip(ds.meta["robot"], ds.meta["episode"], ds.meta["oracle_p_unstable"])}
    obs_col = ds.meta.get("observable_oracle_p_unstable")
    observable = ({(str(r), int(e)): o for r, e, o in zip(ds.meta["robot"], ds.meta["episode"], obs_col)}
                  if obs_col is not None else {})
    live = {}
    for line in live_path.read_text().splitlines():
        if line.strip():
            e = json.loads(line)
            live[(str(e["robot"]), int(e["episode"]))] = e
    joined = sorted(k for k in offline if k in live and live[k].get("decision_p") is not None)
    only_offline = sorted(k for k in offline if k not in joined)
    only_live = sorted(k for k, e in live.items() if e.get("unstable") is not None and e.get("decision_p") is not None
                       and k not in offline)
    n = len(joined)
    right_off = sum((offline[k] >= threshold) == label[k] for k in joined)
    right_live = sum((live[k]["decision_p"] >= threshold) == label[k] for k in joined)
    dp = np.array([abs(offline[k] - live[k]["decision_p"]) for k in joined]) if joined else np.zeros(0)
    flipped = [k for k in joined if (offline[k] >= threshold) != (live[k]["decision_p"] >= threshold)]
    # The offline decision window ends exactly where the stability phase starts; live, the metrics service takes
    # the last window *the windowing service emitted* at or before that start — on the spec's hop grid, so up to
    # one hop earlier. Same end → the same window (tests/tests/windows_skew.rs), so the same p up to ONNX
    # Runtime's batch-size rounding.
    same_end = [k for k in joined if live[k].get("decision_end_ns") is not None
                and live[k]["decision_end_ns"] == live[k].get("stability_start_ns")]
    earlier = [k for k in joined if k not in same_end]
    gap_ms = np.array([(live[k]["stability_start_ns"] - live[k]["decision_end_ns"]) / 1e6 for k in earlier
                       if live[k].get("decision_end_ns") is not None and live[k].get("stability_start_ns") is not None])
    dp_same = np.array([abs(offline[k] - live[k]["decision_p"]) for k in same_end])
    right_oracle = sum((float(oracle[k]) >= 0.5) == label[k] for k in joined if oracle.get(k) is not None)
    n_oracle = sum(oracle.get(k) is not None for k in joined)
    right_obs = sum((float(observable[k]) >= 0.5) == label[k] for k in joined if observable.get(k) is not None)
    n_obs = sum(observable.get(k) is not None for k in joined)
    stable = [k for k in live if live[k].get("unstable") is False]
    unstable = [k for k in live if live[k].get("unstable") is True]
    reasons = {}
    for k in only_offline:
        if k not in live:
            reasons[f"{k[0]}/{k[1]}"] = "not finalised by the live metrics service (episode not replayed or cut off)"
        else:
            reasons[f"{k[0]}/{k[1]}"] = "finalised live without a decision-point prediction (no window ended by the stability start)"
    return {
        "archive": str(archive), "model": str(model), "threshold": threshold,
        "episodes": {"offline": len(offline), "live_labelled": sum(e.get("unstable") is not None for e in live.values()),
                     "joined": n, "only_offline": len(only_offline), "only_live": len(only_live)},
        "offline_accuracy": right_off / n if n else None, "offline_interval": wilson(right_off, n),
        "live_accuracy": right_live / n if n else None, "live_interval": wilson(right_live, n),
        "oracle_accuracy": right_oracle / n_oracle if n_oracle else None,
        "observable_oracle_accuracy": right_obs / n_obs if n_obs else None,
        "abs_dp": {"max": float(dp.max()) if n else None, "mean": float(dp.mean()) if n else None,
                   "p99": float(np.quantile(dp, 0.99)) if n else None},
        "flipped": [{"robot": k[0], "episode": k[1], "offline_p": offline[k], "live_p": live[k]["decision_p"],
                     "live_window_ends_before_ms": (live[k]["stability_start_ns"] - live[k]["decision_end_ns"]) / 1e6
                     if live[k].get("decision_end_ns") is not None and live[k].get("stability_start_ns") is not None
                     else None} for k in flipped],
        "same_window": {"episodes": len(same_end), "abs_dp_max": float(dp_same.max()) if len(dp_same) else None},
        "earlier_window": {"episodes": len(earlier), "gap_ms_mean": float(gap_ms.mean()) if len(gap_ms) else None,
                           "gap_ms_max": float(gap_ms.max()) if len(gap_ms) else None,
                           "flipped": sum(k in earlier for k in flipped)},
        "missing": reasons,
        "alerts": {"stable": len(stable), "stable_alerted": sum(bool(live[k].get("alerted")) for k in stable),
                   "unstable": len(unstable), "unstable_alerted": sum(bool(live[k].get("alerted")) for k in unstable),
                   "lead_time_s": _lead_times([live[k].get("lead_time_s") for k in unstable if live[k].get("alerted")])},
    }


def _lead_times(leads: list) -> dict:
    """Of the alerted unstable episodes: how many have a slip onset (lead time = onset - first alert), how many
    of those were alerted before it, and the lead times' median and 10th percentile."""
    x = np.asarray([v for v in leads if v is not None], float)
    return {"alerted": len(leads), "with_onset": len(x), "before_onset": int((x > 0).sum()),
            "median": float(np.median(x)) if len(x) else None, "p10": float(np.quantile(x, 0.1)) if len(x) else None}


def _fmt(v, digits: int | None = None) -> str:
    if v is None:
        return "—"
    return f"{v:.{digits}f}" if digits is not None else f"{v:.2e}"


def _lead_sentence(lt: dict | None) -> str:
    if not lt or not lt["with_onset"]:
        return ""
    return (f" Of the {lt['with_onset']} alerted unstable episodes with a slip onset, {lt['before_onset']} were alerted"
            f" before it; lead time (onset − first alert) median {lt['median']:.2f} s, 10th percentile {lt['p10']:.2f} s.")


def markdown(r: dict) -> str:
    e, a = r["episodes"], r["alerts"]
    pct = lambda v: "—" if v is None else f"{100 * v:.1f} %"  # noqa: E731
    iv = lambda t: f"{100 * t[0]:.1f}–{100 * t[1]:.1f} %"  # noqa: E731
    lines = [
        f"| | accuracy | 95 % interval |", "|---|---:|---:|",
        f"| live (replay → window → infer → metrics) | {pct(r['live_accuracy'])} | {iv(r['live_interval'])} |",
        f"| offline (dataset builder + ONNX Runtime) | {pct(r['offline_accuracy'])} | {iv(r['offline_interval'])} |",
        f"| observable oracle | {pct(r['observable_oracle_accuracy'])} | |",
        f"| full-information oracle | {pct(r['oracle_accuracy'])} | |",
        "",
        f"{e['joined']} labelled episodes scored both ways ({e['offline']} offline, {e['live_labelled']} labelled live;"
        f" {e['only_offline']} only offline, {e['only_live']} only live). |Δp| between the two scores: max"
        f" {r['abs_dp']['max']:.2e}, mean {r['abs_dp']['mean']:.2e}; decisions that differ: {len(r['flipped'])}.",
        f"Why: offline, the decision window ends exactly at the stability start; live, it is the last window the"
        f" windowing service emitted at or before it, on the spec's hop grid. {r['same_window']['episodes']} episodes"
        f" got the same window both ways (max |Δp| {_fmt(r['same_window']['abs_dp_max'])}); in"
        f" {r['earlier_window']['episodes']} the live window ended earlier (mean {_fmt(r['earlier_window']['gap_ms_mean'], 0)} ms,"
        f" max {_fmt(r['earlier_window']['gap_ms_max'], 0)} ms), and those account for"
        f" {r['earlier_window']['flipped']} of the {len(r['flipped'])} decisions that differ.",
        f"Live predictive alerts: {a['stable_alerted']} of {a['stable']} stable episodes"
        f" ({pct(a['stable_alerted'] / a['stable'] if a['stable'] else None)}), {a['unstable_alerted']} of"
        f" {a['unstable']} unstable ({pct(a['unstable_alerted'] / a['unstable'] if a['unstable'] else None)})."
        + _lead_sentence(a.get("lead_time_s")),
    ]
    if r["missing"]:
        lines += ["", "Scored offline only:"] + [f"- {k}: {why}" for k, why in list(r["missing"].items())[:20]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--archive", required=True, type=Path)
    ap.add_argument("--live", required=True, type=Path, help="the `temu metrics --episodes` file of the replay")
    ap.add_argument("--model", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--temu", default=os.environ.get("TEMU_BIN", "temu"))
    ap.add_argument("--threshold", type=float, default=0.5)
    ap.add_argument("--card", type=Path, help="a model card whose `## Live` section is replaced by the result")
    ap.add_argument("--command", default="", help="the commands that made the run, quoted in the card")
    a = ap.parse_args(argv)
    r = compare(a.archive, a.live, a.model, a.out, a.temu, a.threshold)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "live_vs_offline.json").write_text(json.dumps(r, indent=2) + "\n")
    md = markdown(r)
    (a.out / "live_vs_offline.md").write_text(md)
    print(md)
    if a.card:
        update_card(a.card, md, a.command)
    return 0


def update_card(card: Path, md: str, command: str) -> None:
    """Replaces (or appends) the card's `## Live` section, up to the next `## ` heading."""
    text = card.read_text()
    section = "## Live (fresh simulator seeds, through the pipeline)\n\n" + md
    if command:
        section += "\n```sh\n" + command.strip() + "\n```\n"
    start = text.find("## Live")
    if start < 0:
        at = text.find("## Reproduce")
        text = text[:at] + section + "\n" + text[at:] if at >= 0 else text.rstrip() + "\n\n" + section
    else:
        end = text.find("\n## ", start + 3)
        text = text[:start] + section + ("\n" + text[end + 1:] if end >= 0 else "")
    card.write_text(text)


if __name__ == "__main__":
    sys.exit(main())
