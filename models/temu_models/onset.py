"""The slip-onset task ("slipping now"): per-window labels, event metrics per episode, and the alert
threshold, beside the seeds' predictive task.

The predictive model answers, once per episode from the window that ends where the stability phase starts,
"will this grasp fail during the shake?". The onset model answers at every tactile frame "is the object
slipping now?", from a short window (`models/onset/spec.json`: 15 × 33.3 ms = 0.5 s, one window ending at
each tactile frame, `end_ns` = frame stamp + 1). Its dataset is `temu dataset build --sliding` output; only
windows of kind `sliding` are used.

Columns it needs (`data.load` puts them in `Dataset.meta`): `robot`, `episode`, `end_ns` (exclusive),
`kind`, `slip_onset_ns` (null: the simulator's start of gross slip in the stability phase of an unstable
episode), `phase` (the phase at `end_ns - 1`), and `label` (`Dataset.labels`, 1 = unstable episode).

Label rules (`onset_labels`). A window's last instant is t = end_ns − 1. Rule `slip_state` needs the slip
ground truth of every window (columns `slipping` and `since_slip_ns`, written by `temu dataset build
--slip-state` from the simulator's `slip_state` events); the label is the state itself; G = `gap_ns` (100 ms by default):

| case | label |
|---|---|
| slipping at t | positive (1): slipping now |
| not slipping, the latest slip ended less than G before t | excluded: it just stopped — the window still holds the slip's vibration |
| otherwise (never slipped by t, or the latest slip ended ≥ G before t) | negative (0) |

Rule `onset_window` (the default, and the shipped model's) needs only the episode's onset: o = the episode's
`slip_onset_ns`; A = `after_ns` (1 s by default):

| case | label |
|---|---|
| o known, 0 ≤ t − o < A, phase(t) = `stability` | positive (1): slipping now |
| o known, t − o ≥ A | excluded: slipping for long, or dropped — ambiguous |
| o known, 0 ≤ t − o < A, phase(t) ≠ `stability` (the slip outlives the shake: `retract`/`release`) | excluded: slipping, but outside the phase the detector is scored on |
| unstable episode (label 1) without a known o | excluded: no ground truth to place the onset |
| otherwise: stable episodes (label 0) everywhere, unstable ones before o | negative (0) |

Event metrics (`event_metrics`), on the `sliding` windows of each (robot, episode), in `end_ns` order, at a
threshold thr on p = sigmoid(slip_logit):

- unstable episode (o known): `detected` when some window with t ∈ [o, o + A) in phase `stability` has
  p ≥ thr; its latency is (t of the first such window − o) in ms — offline, in sensor time, quantised to
  the tactile frame period (the live latency, with transport and inference, is the pipeline's to measure);
  `early` when some window before o (t < o) in phase `pose` or `stability` has p ≥ thr (an alarm before
  the slip began);
- stable episode (label 0): `false_alarm` when some window in phase `pose` or `stability` (the object is
  held up) has p ≥ thr. Windows in other phases (approach, grasping, retract, release) never count: the
  object is not held there, and no service alert is acted on there.

The threshold (`choose_threshold`), on the val split: over the grid `THRESHOLD_GRID`, the thresholds whose
false-alarm rate is ≤ `max_false_alarm` (5 %); among them those with the highest detection rate; among
those the lowest false-alarm rate; and of what is left (a contiguous run of grid points with the same val
detection and false-alarm rates) the middle one, to keep a margin on both sides. If no grid point meets
the false-alarm bound, the fallback is the grid points with the lowest false-alarm rate, then the highest
detection rate, then the middle one; `constraint_met` is then false.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .data import Dataset, DatasetError
from .metrics import scores

DEFAULT_AFTER_NS = 1_000_000_000
DEFAULT_GAP_NS = 100_000_000
HELD_PHASES = ("pose", "stability")
DETECT_PHASE = "stability"
MAX_FALSE_ALARM = 0.05
# Candidate thresholds: 0.001 … 0.999 in steps of 0.001, and a few closer to 1 for saturated models; all
# exact at six decimals (the precision `temu.alert_threshold` is written with) and strictly inside (0, 1).
THRESHOLD_GRID = np.round(
    np.unique(np.concatenate([np.linspace(0.001, 0.999, 999), [0.9995, 0.9999, 0.99995, 0.99999, 0.999999]])), 6
)


# ----------------------------------------------------------------------------- columns


def _require(ds: Dataset, *cols: str) -> None:
    missing = [c for c in cols if c not in ds.meta]
    if missing:
        raise DatasetError(
            f"{ds.root}: the onset task needs the window column(s) {', '.join(missing)}; rebuild the dataset with "
            f"a `temu dataset build` that writes them (`--sliding`, with `phase`)"
        )


def _onsets(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(`slip_onset_ns` as int64 with 0 where null, known bool)."""
    raw = ds.meta["slip_onset_ns"]
    if raw.dtype == object:
        known = np.array([v is not None for v in raw], dtype=bool)
        onset = np.array([int(v) if v is not None else 0 for v in raw], dtype=np.int64)
    else:
        onset = raw.astype(np.int64)
        known = np.ones(len(raw), dtype=bool)
    return onset, known


def last_instant(ds: Dataset) -> np.ndarray:
    """t = end_ns − 1 (int64): the window's last nanosecond (`end_ns` is exclusive)."""
    return ds.meta["end_ns"].astype(np.int64) - 1


def _phase(ds: Dataset) -> np.ndarray:
    return np.asarray(ds.meta["phase"], dtype=object)


# ----------------------------------------------------------------------------- labels


LABEL_RULES = ("onset_window", "slip_state")


def has_slip_state(ds: Dataset) -> bool:
    """Whether every window of `ds` carries the slip ground truth (`slipping` set) that rule `slip_state` needs."""
    if "slipping" not in ds.meta or "since_slip_ns" not in ds.meta or len(ds) == 0:
        return False
    return all(v is not None for v in ds.meta["slipping"])


def onset_labels(ds: Dataset, after_ns: int = DEFAULT_AFTER_NS, gap_ns: int = DEFAULT_GAP_NS,
                 rule: str = "onset_window") -> tuple[np.ndarray, np.ndarray]:
    """(labels float32 [N], keep bool [N]) of the slip-onset task — the rules in the module docstring.
    `slip_state`: positive while slipping at t; excluded when the latest slip ended less than `gap_ns` before t;
    negative otherwise. `onset_window`: positive when 0 ≤ t − onset < `after_ns` in phase `stability`; excluded
    when t − onset ≥ `after_ns`, when the episode is slipping (t ≥ onset) outside `stability`, or when an
    unstable episode has no onset; negative otherwise (stable episodes everywhere, unstable ones before the
    onset). Excluded rows have label 0 and keep False."""
    if rule not in LABEL_RULES:
        raise ValueError(f"unknown label rule {rule!r} (one of {', '.join(LABEL_RULES)})")
    if after_ns < 1:
        raise ValueError("after_ns must be at least 1 ns")
    if gap_ns < 0:
        raise ValueError("gap_ns must not be negative")
    if rule == "slip_state":
        if not has_slip_state(ds):
            raise DatasetError(
                f"{ds.root}: label rule slip_state needs the slip ground truth of every window (columns `slipping`, "
                f"`since_slip_ns`): rebuild it with `temu dataset build --slip-state`, from an archive whose events carry "
                f"`slip_state` (the simulator's)"
            )
        slipping = np.array([bool(v) for v in ds.meta["slipping"]], dtype=bool)
        since = np.array([-1 if v is None else int(v) for v in ds.meta["since_slip_ns"]], dtype=np.int64)
        just_stopped = ~slipping & (since > 0) & (since < gap_ns)
        return slipping.astype(np.float32), ~just_stopped
    _require(ds, "end_ns", "slip_onset_ns", "phase")
    onset, known = _onsets(ds)
    t = last_instant(ds)
    since = t - onset  # meaningful where known
    stability = _phase(ds) == DETECT_PHASE
    slipping = known & (since >= 0)
    positive = slipping & (since < after_ns) & stability
    excluded = (slipping & ~positive) | (~known & (ds.labels > 0.5))
    labels = positive.astype(np.float32)
    return labels, ~excluded


def onset_dataset(ds: Dataset, after_ns: int = DEFAULT_AFTER_NS, gap_ns: int = DEFAULT_GAP_NS,
                  rule: str = "onset_window") -> Dataset:
    """`ds` without its excluded rows, its labels replaced by the onset labels (`onset_labels`). The
    episode label stays in `meta["episode_label"]`, which `event_metrics` uses."""
    labels, keep = onset_labels(ds, after_ns, gap_ns, rule)
    ds.meta["episode_label"] = ds.labels.copy()
    out = ds.select(keep)
    del ds.meta["episode_label"]
    out.labels = labels[keep]
    return out


def _episode_labels(ds: Dataset) -> np.ndarray:
    return ds.meta["episode_label"] if "episode_label" in ds.meta else ds.labels


# ----------------------------------------------------------------------------- episodes


@dataclass
class EpisodeWindows:
    """One episode's `sliding` windows in `end_ns` order, with the masks the event rules use."""

    robot: str
    episode: int
    unstable: bool  # has a known slip onset
    onset_ns: int | None
    t: np.ndarray  # last instants, int64
    p: np.ndarray  # probabilities
    detect: np.ndarray  # t ∈ [onset, onset + after) and phase stability
    before: np.ndarray  # t < onset and phase pose/stability (an alarm here is early)
    held: np.ndarray  # phase pose/stability


def episodes(ds: Dataset, p: np.ndarray, after_ns: int = DEFAULT_AFTER_NS) -> tuple[list[EpisodeWindows], int]:
    """The episodes of `ds`'s `sliding` windows, and how many unstable episodes were skipped for want of a
    known onset. `p` is per row of `ds`. `ds` may be the full or the `onset_dataset` form: excluded windows
    play no part in any event rule. Episodes are those labelled 1 with a known onset (unstable) and those
    labelled 0 (stable); the episode label is `meta["episode_label"]` when present, else `ds.labels`."""
    _require(ds, "robot", "episode", "end_ns", "slip_onset_ns", "phase")
    p = np.asarray(p, dtype=np.float64).ravel()
    if len(p) != len(ds):
        raise ValueError(f"{len(p)} probabilities for {len(ds)} windows")
    rows = np.arange(len(ds))
    if "kind" in ds.meta:
        rows = rows[np.asarray(ds.meta["kind"], dtype=object) == "sliding"]
    if len(rows) == 0:
        return [], 0
    robot = np.asarray(ds.meta["robot"], dtype=object)[rows]
    ep = ds.meta["episode"][rows].astype(np.int64)
    t = last_instant(ds)[rows]
    _, rcode = np.unique(robot.astype(str), return_inverse=True)
    order = np.lexsort((t, ep, rcode))
    rows, rcode, ep, t = rows[order], rcode[order], ep[order], t[order]
    starts = np.flatnonzero(np.r_[True, (rcode[1:] != rcode[:-1]) | (ep[1:] != ep[:-1])])
    ends = np.r_[starts[1:], len(rows)]
    onset, known = _onsets(ds)
    phase = _phase(ds)
    held_all = np.isin(phase, HELD_PHASES)
    stab_all = phase == DETECT_PHASE
    ep_label = _episode_labels(ds)
    out: list[EpisodeWindows] = []
    skipped = 0
    for s, e in zip(starts, ends):
        r = rows[s:e]
        tt = t[s:e]
        first = r[0]
        has_onset = bool(known[r].any())
        if has_onset:
            o = int(onset[r][known[r]][0])
            since = tt - o
            detect = (since >= 0) & (since < after_ns) & stab_all[r]
            before = (since < 0) & held_all[r]
        elif ep_label[first] > 0.5:
            skipped += 1
            continue
        else:
            o = None
            detect = np.zeros(len(r), dtype=bool)
            before = held_all[r].copy()
        out.append(EpisodeWindows(robot=str(ds.meta["robot"][first]),
                                  episode=int(ep[s]), unstable=has_onset, onset_ns=o, t=tt, p=p[r],
                                  detect=detect, before=before, held=held_all[r]))
    return out, skipped


# ----------------------------------------------------------------------------- event metrics


def _rate(k: int, n: int) -> float | None:
    return k / n if n else None


def _latency_stats(lat: list[float]) -> dict[str, float | None]:
    if not lat:
        return {"p50": None, "p90": None, "p99": None, "mean": None, "max": None}
    a = np.asarray(lat, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "mean": float(a.mean()), "max": float(a.max())}


def event_metrics_of(eps: list[EpisodeWindows], thr: float, skipped: int = 0,
                     after_ns: int = DEFAULT_AFTER_NS) -> dict:
    """`event_metrics` on episodes already grouped (`episodes`)."""
    lat: list[float] = []
    n_u = n_s = det = early = fa = 0
    for e in eps:
        alarm = e.p >= thr
        if e.unstable:
            n_u += 1
            hits = np.flatnonzero(alarm & e.detect)
            if len(hits):
                det += 1
                lat.append((int(e.t[hits[0]]) - int(e.onset_ns)) / 1e6)
            early += bool((alarm & e.before).any())
        else:
            n_s += 1
            fa += bool((alarm & e.held).any())
    return {
        "thr": float(thr),
        "after_ns": int(after_ns),
        "episodes": {"unstable": n_u, "stable": n_s, "skipped_unknown_onset": int(skipped)},
        "detected": det,
        "detection_rate": _rate(det, n_u),
        "latency_ms": _latency_stats(lat),
        "early": early,
        "early_alarm_rate": _rate(early, n_u),
        "false_alarms": fa,
        "false_alarm_rate": _rate(fa, n_s),
    }


def event_metrics(ds: Dataset, p: np.ndarray, thr: float, after_ns: int = DEFAULT_AFTER_NS) -> dict:
    """Per-episode event metrics at threshold `thr` (rules in the module docstring), `p` per row of `ds`:
    `detection_rate` (share of unstable episodes detected), `latency_ms` {p50, p90, p99, mean, max} over the
    detected ones, `early_alarm_rate` (share of unstable episodes alarmed before the onset while held),
    `false_alarm_rate` (share of stable episodes alarmed while held), the counts behind them (`episodes`,
    `detected`, `early`, `false_alarms`), `thr` and `after_ns`. A rate with no episode to count is None."""
    eps, skipped = episodes(ds, p, after_ns)
    return event_metrics_of(eps, thr, skipped, after_ns)


# ----------------------------------------------------------------------------- window metrics


def auroc(labels: np.ndarray, scores_: np.ndarray) -> float | None:
    """Area under the ROC curve (Mann–Whitney U with mid-ranks for ties); None with one class only."""
    y = np.asarray(labels).ravel() > 0.5
    s = np.asarray(scores_, dtype=np.float64).ravel()
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return None
    _, inv, counts = np.unique(s, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    mid = ends - (counts - 1) / 2.0  # 1-based mid-rank of each distinct value
    ranks = mid[inv]
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def average_precision(labels: np.ndarray, scores_: np.ndarray) -> float | None:
    """Average precision (area under the precision–recall step curve, ties grouped); None without positives."""
    y = np.asarray(labels).ravel() > 0.5
    s = np.asarray(scores_, dtype=np.float64).ravel()
    n1 = int(y.sum())
    if n1 == 0:
        return None
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    last = np.r_[np.flatnonzero(s[1:] != s[:-1]), len(s) - 1]  # end of each group of equal scores
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / n1
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def sigmoid(logits: np.ndarray) -> np.ndarray:
    """p = sigmoid(logit) in float64, without overflow for large |logit|."""
    x = np.asarray(logits, dtype=np.float64)
    return np.exp(-np.logaddexp(0.0, -x))


def window_metrics(labels: np.ndarray, logits: np.ndarray, thr: float) -> dict:
    """Window-level metrics at probability threshold `thr`: `metrics.scores` (n, loss, accuracy, precision,
    recall, F1, confusion counts) plus `auroc`, `average_precision`, `positives` and `thr`."""
    labels = np.asarray(labels, dtype=np.float32)
    logits = np.asarray(logits, dtype=np.float64)
    out = scores(labels, logits, threshold=thr)
    out["thr"] = float(thr)
    out["positives"] = int((labels > 0.5).sum())
    p = sigmoid(logits)
    out["auroc"] = auroc(labels, p)
    out["average_precision"] = average_precision(labels, p)
    return out


# ----------------------------------------------------------------------------- threshold


def _max_or(x: np.ndarray, mask: np.ndarray) -> float:
    return float(x[mask].max()) if mask.any() else -np.inf


def choose_threshold(ds: Dataset, p: np.ndarray, after_ns: int = DEFAULT_AFTER_NS,
                     max_false_alarm: float = MAX_FALSE_ALARM, grid: np.ndarray | None = None) -> tuple[float, dict]:
    """The alert threshold on `ds` (the val split) with probabilities `p` — the rule in the module docstring:
    the highest detection rate with a false-alarm rate ≤ `max_false_alarm`, then the lowest false-alarm rate,
    then the middle of the tied grid points; failing the bound, the lowest false-alarm rate, then the highest
    detection rate, then the middle. Returns (thr, {"thr", "rule", "max_false_alarm", "constraint_met",
    "val_detection_rate", "val_false_alarm_rate", "grid_points", "tied_range"})."""
    grid = THRESHOLD_GRID if grid is None else np.asarray(grid, dtype=np.float64)
    eps, skipped = episodes(ds, p, after_ns)
    # An episode is detected at thr iff its best in-window p ≥ thr; a stable one false-alarms iff its best
    # held p ≥ thr: both rates follow from one maximum per episode.
    det_max = np.array([_max_or(e.p, e.detect) for e in eps if e.unstable])
    fa_max = np.array([_max_or(e.p, e.held) for e in eps if not e.unstable])
    det = (det_max[None, :] >= grid[:, None]).mean(axis=1) if len(det_max) else np.zeros(len(grid))
    fa = (fa_max[None, :] >= grid[:, None]).mean(axis=1) if len(fa_max) else np.zeros(len(grid))
    ok = fa <= max_false_alarm + 1e-12
    if ok.any():
        cand = ok & (det == det[ok].max())
        cand &= fa == fa[cand].min()
    else:
        cand = fa == fa.min()
        cand &= det == det[cand].max()
    idx = np.flatnonzero(cand)
    i = int(idx[len(idx) // 2])
    thr = float(grid[i])
    info = {
        "thr": thr,
        "rule": (f"val split: max detection rate s.t. false-alarm rate <= {max_false_alarm:g}, then min false-alarm "
                 f"rate, then the middle of the tied grid points (fallback: min false-alarm rate)"),
        "max_false_alarm": float(max_false_alarm),
        "constraint_met": bool(ok.any()),
        "val_detection_rate": float(det[i]) if len(det_max) else None,
        "val_false_alarm_rate": float(fa[i]) if len(fa_max) else None,
        "val_episodes": {"unstable": int(len(det_max)), "stable": int(len(fa_max)), "skipped_unknown_onset": skipped},
        "grid_points": int(len(grid)),
        "tied_range": [float(grid[idx[0]]), float(grid[idx[-1]])],
    }
    return thr, info
