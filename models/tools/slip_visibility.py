"""How visible is a slip to the slip-onset model's inputs? Per-frame measurements on an onset dataset built with
the simulator's slip ground truth (`temu dataset build --spec models/onset/spec.json --sliding`, columns
`slipping` / `since_slip_ns`), for BENCHMARKS.md:

1. the share of the windows in the second after an episode's onset (the `onset_window` rule's positives) that end
   while the object slips, and a model-free probe: AUROC of the mean |Δ| between the window's last tactile frame and the frame k timesteps
   before it, and of the last readings' F/T change, for "slipping now" against held frames that are not
   (pose/stability phases; frames less than 100 ms after a slip ended are left out, as in the `slip_state` rule),
   and of the shift of the contact's shading centroid;
2. for each ONNX model given: its p on the slipping frames and on the stability phase of stable episodes (does it
   score the slip, or the shake?), and its per-episode detection on the val/test part of the leave-objects-out
   split at the threshold that keeps val false alarms ≤ 5 % — detected when any window in the shake at or after
   the onset alarms (the issue's "alerted during the shake"), and within the first second (the card's rule).

    python models/tools/slip_visibility.py DATASET [MODEL.onnx ...]
"""

from __future__ import annotations

import glob
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from temu_models import data  # noqa: E402
from temu_models.onset import DEFAULT_GAP_NS, THRESHOLD_GRID, auroc, episodes, has_slip_state  # noqa: E402

HELD = ("pose", "stability")


def frame_probe(root: Path) -> None:
    w = pq.read_table(sorted(glob.glob(str(root / "windows" / "*.parquet"))),
                      columns=["kind", "phase", "slipping", "since_slip_ns", "tactile_frames", "tactile_reference",
                               "slip_onset_ns", "end_ns"])
    fr = pq.read_table(sorted(glob.glob(str(root / "frames" / "tactile" / "*.parquet"))), columns=["pixels"])
    raw = fr["pixels"].combine_chunks()
    side = int(round((raw.type.byte_width / 3) ** 0.5))
    pix = np.frombuffer(raw.buffers()[1], dtype=np.uint8)[: len(raw) * raw.type.byte_width]
    pix = pix.reshape(len(raw), 3, side, side).astype(np.float32)
    kind = np.asarray(w["kind"].to_pylist(), dtype=object)
    phase = np.asarray(w["phase"].to_pylist(), dtype=object)
    slipping = np.array([bool(v) for v in w["slipping"].to_pylist()])
    since = np.array([-1 if v is None else v for v in w["since_slip_ns"].to_pylist()])
    idx = np.array(w["tactile_frames"].to_pylist())
    use = (kind == "sliding") & np.isin(phase, HELD) & ~(~slipping & (since > 0) & (since < DEFAULT_GAP_NS))
    onset = np.array([np.nan if v is None else v for v in w["slip_onset_ns"].to_pylist()], dtype=np.float64)
    after = np.asarray(w["end_ns"].to_numpy(), dtype=np.float64) - 1 - onset
    first_second = (kind == "sliding") & (phase == "stability") & (after >= 0) & (after < 1e9)
    print(f"windows in the second after the onset (stability): {int(first_second.sum())}, slipping at their end "
          f"{100 * slipping[first_second].mean():.1f} %")
    print(f"tactile {side}x{side}: {int((use & slipping).sum())} slipping / {int((use & ~slipping).sum())} held frames")
    for k in (1, 2, 4, 8, idx.shape[1] - 1):
        a, b = idx[:, -1], idx[:, -1 - k]
        ok = use & (a >= 0) & (b >= 0)
        d = np.abs(pix[a[ok]] - pix[b[ok]]).mean(axis=(1, 2, 3))
        print(f"  |frame(t) - frame(t-{k})|: AUROC {auroc(slipping[ok], d):.3f}")
    # Where the contact is: the centroid of the shading above the reference frame (the markers darken, the
    # pressed gel brightens); a slide of the object moves it, the markers' elastic shear does not.
    ref = np.array(w["tactile_reference"].to_pylist())
    yy, xx = np.mgrid[0:side, 0:side]

    def centroid(frames: np.ndarray, refs: np.ndarray) -> np.ndarray:
        shade = np.clip(pix[frames].sum(axis=1) - pix[refs].sum(axis=1) - 20.0, 0.0, None)
        mass = shade.sum(axis=(1, 2)) + 1e-3
        return np.stack([(shade * xx).sum(axis=(1, 2)) / mass, (shade * yy).sum(axis=(1, 2)) / mass], axis=1)

    for k in (1, 4, 8):
        ok = use & (idx[:, -1] >= 0) & (idx[:, -1 - k] >= 0) & (ref >= 0)
        shift = np.linalg.norm(centroid(idx[ok, -1], ref[ok]) - centroid(idx[ok, -1 - k], ref[ok]), axis=1)
        print(f"  contact centroid shift over {k} frames: AUROC {auroc(slipping[ok], shift):.3f}")


def model_report(ds, model: Path) -> None:
    from model_scoring import onnx_p

    p = onnx_p(model, ds, 512)
    phase, lab = ds.meta["phase"], ds.labels
    slipping = np.array([bool(v) for v in ds.meta["slipping"]])
    scored = ds.splits["objects"] != "train"
    stable_shake = scored & (lab < 0.5) & (phase == "stability")
    slip = scored & slipping & np.isin(phase, HELD)
    q = lambda m: " / ".join(f"{v:.2f}" for v in np.percentile(p[m], [10, 50, 90, 99]))  # noqa: E731
    print(f"{model}: p10/50/90/99 on slipping frames {q(slip)}; stability phase of stable episodes {q(stable_shake)}")
    parts = {}
    for part in ("val", "test"):
        m = ds.splits["objects"] == part
        sub = ds.select(m)
        parts[part] = (episodes(sub, p[m], after_ns=10**15)[0], episodes(sub, p[m])[0])

    def rates(eps_shake, eps_second, thr):
        st = [e for e in eps_shake if not e.unstable]
        fa = np.mean([(e.p[e.held] >= thr).any() for e in st])
        shake = np.mean([(e.p[e.detect] >= thr).any() for e in eps_shake if e.unstable])
        second = np.mean([(e.p[e.detect] >= thr).any() for e in eps_second if e.unstable])
        return fa, second, shake

    thr = max((t for t in THRESHOLD_GRID if rates(*parts["val"], t)[0] <= 0.05),
              key=lambda t: (rates(*parts["val"], t)[2], -t), default=None)
    if thr is None:
        print("  no threshold keeps val false alarms <= 5 %")
        return
    for part in ("val", "test"):
        fa, second, shake = rates(*parts[part], thr)
        n_u = sum(e.unstable for e in parts[part][0])
        n_s = len(parts[part][0]) - n_u
        print(f"  {part} at {thr:.3f}: false alarms {100 * fa:.1f} % of {n_s} stable; detected within 1 s of the onset "
              f"{100 * second:.1f} %, during the shake {100 * shake:.1f} % of {n_u} unstable")


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    root = Path(argv[0])
    frame_probe(root)
    if argv[1:]:
        ds = data.load(root, kinds=("sliding",)).for_split("objects")
        if not has_slip_state(ds):
            print(f"{root}: no slip ground truth (columns slipping, since_slip_ns)", file=sys.stderr)
            return 2
        ft = ds.raw["ft"].reshape(len(ds), -1, 6) if "ft" in ds.raw else None
        if ft is not None:
            slipping = np.array([bool(v) for v in ds.meta["slipping"]])
            since = np.array([-1 if v is None else v for v in ds.meta["since_slip_ns"]])
            use = np.isin(ds.meta["phase"], HELD) & ~(~slipping & (since > 0) & (since < DEFAULT_GAP_NS))
            d = np.sqrt((np.diff(ft[:, -6:, :3], axis=1) ** 2).mean(axis=(1, 2)))
            print(f"F/T change over the last 6 readings: AUROC {auroc(slipping[use], d[use]):.3f}")
        for model in argv[1:]:
            model_report(ds, Path(model))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
