"""The slip-onset task: labels at the rule's boundaries, event metrics and the threshold on hand-made
probabilities, `data.load` of the new columns, and `temu-models onset` end to end on a small synthetic
dataset folder in the builder's layout (spec.json, dataset.json, windows/part-000000.parquet)."""

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from temu_models import cli, data
from temu_models.data import Dataset, DatasetError
from temu_models.export import read_metadata
from temu_models.onset import (
    auroc,
    average_precision,
    choose_threshold,
    event_metrics,
    has_slip_state,
    onset_dataset,
    onset_labels,
)

SPEC = Path(__file__).resolve().parents[1] / "onset" / "spec.json"
MS = 1_000_000
A = 1_000 * MS  # the default after_ns

# ----------------------------------------------------------------------------- in-memory rows


def rows(spec: list[tuple], robot_of=None) -> Dataset:
    """A meta-only Dataset from (episode, label, onset_ns | None, t_ns, phase) tuples (t = end_ns − 1)."""
    n = len(spec)
    ep = np.array([s[0] for s in spec], dtype=np.uint64)
    label = np.array([s[1] for s in spec], dtype=np.float32)
    onset = np.array([s[2] for s in spec], dtype=object)
    end = np.array([s[3] + 1 for s in spec], dtype=np.int64)
    phase = np.array([s[4] for s in spec], dtype=object)
    robot = np.array([robot_of(s) if robot_of else "r0" for s in spec], dtype=object)
    meta = {"robot": robot, "episode": ep, "end_ns": end, "kind": np.array(["sliding"] * n, dtype=object),
            "slip_onset_ns": onset, "phase": phase}
    parts = np.array(["val"] * n, dtype=object)
    return Dataset(root=Path("/mem/onset"), spec={"timesteps": 1}, info={"inputs": {}}, inputs={}, masks={},
                   labels=label, splits={"random": parts, "objects": parts, "poses": parts}, meta=meta)


O = 10_000 * MS  # an onset


def test_onset_labels_at_the_rule_boundaries():
    cases = [
        # (episode, label, onset, t, phase) → (label, keep)
        ((0, 0, None, O, "stability"), (0, True)),          # stable episode: negative everywhere
        ((0, 0, None, O + 2 * A, "retract"), (0, True)),
        ((1, 1, O, O - 1, "stability"), (0, True)),         # just before the onset
        ((1, 1, O, O - 500 * MS, "pose"), (0, True)),       # pose, before the onset
        ((1, 1, O, O, "stability"), (1, True)),             # t == onset
        ((1, 1, O, O + A - 1, "stability"), (1, True)),     # last positive instant
        ((1, 1, O, O + A, "stability"), (0, False)),        # slipping for long: ambiguous
        ((1, 1, O, O + 5 * A, "release"), (0, False)),      # long after (dropped)
        ((1, 1, O, O + 10 * MS, "retract"), (0, False)),    # slipping, but the shake is over
        ((2, 1, None, O, "stability"), (0, False)),         # unstable without a known onset
    ]
    ds = rows([c for c, _ in cases])
    labels, keep = onset_labels(ds)
    assert labels.dtype == np.float32 and keep.dtype == bool
    assert [(int(y), bool(k)) for y, k in zip(labels, keep)] == [w for _, w in cases]
    # A shorter window after the onset moves the boundary.
    labels2, keep2 = onset_labels(ds, after_ns=A // 2)
    assert labels2[5] == 0 and not keep2[5] and labels2[4] == 1
    # The dataset form drops the excluded rows and keeps the episode label for the event metrics.
    sub = onset_dataset(ds)
    assert len(sub) == int(keep.sum()) and sub.labels.tolist() == labels[keep].tolist()
    assert sub.meta["episode_label"].tolist() == ds.labels[keep].tolist()
    assert "episode_label" not in ds.meta


def test_slip_state_labels_follow_the_simulators_slip_state():
    # (episode, label, onset, t, phase), slipping, since_slip_ns → (label, keep)
    cases = [
        ((0, 0, None, O, "stability"), False, None, (0, True)),         # stable, never slipped
        ((0, 0, None, O + 1, "pose"), True, 0, (1, True)),              # a stable episode's brief slip is still a slip
        ((1, 1, O, O - 1, "stability"), False, None, (0, True)),        # before the onset
        ((1, 1, O, O, "stability"), True, 0, (1, True)),                # at the onset
        ((1, 1, O, O + 40 * MS, "stability"), False, 5 * MS, (0, False)),   # just stopped (< G): excluded
        ((1, 1, O, O + 200 * MS, "stability"), False, 100 * MS, (0, True)), # stopped G ago: stuck again
        ((1, 1, O, O + 3 * A, "stability"), True, 0, (1, True)),        # slipping long after the onset
        ((1, 1, O, O + 5 * A, "release"), False, 2 * A, (0, True)),     # dropped long ago
    ]
    ds = rows([c for c, *_ in cases])
    assert not has_slip_state(ds)
    with pytest.raises(DatasetError, match="slip_state"):
        onset_labels(ds, rule="slip_state")
    ds.meta["slipping"] = np.array([c[1] for c in cases], dtype=object)
    ds.meta["since_slip_ns"] = np.array([c[2] for c in cases], dtype=object)
    assert has_slip_state(ds)
    labels, keep = onset_labels(ds, rule="slip_state")
    assert [(int(y), bool(k)) for y, k in zip(labels, keep)] == [c[3] for c in cases]
    labels, keep = onset_labels(ds, gap_ns=0, rule="slip_state")
    assert keep.all(), "no gap: nothing excluded"
    # The default rule ignores the slip state.
    assert onset_labels(ds)[0].tolist() == onset_labels(rows([c for c, *_ in cases]))[0].tolist()
    # One window without the ground truth (an archive that lacks it): the rule cannot be used.
    ds.meta["slipping"][0] = None
    assert not has_slip_state(ds)
    with pytest.raises(ValueError, match="unknown label rule"):
        onset_labels(ds, rule="slipping")


def test_onset_labels_need_the_phase_column():
    ds = rows([(0, 0, None, O, "stability")])
    del ds.meta["phase"]
    with pytest.raises(DatasetError, match="phase"):
        onset_labels(ds)


# ----------------------------------------------------------------------------- event metrics


def _episode_rows():
    """Robot r0 ep 1: unstable, onset O, frames 33 ms apart; ep 2: stable; robot r1 ep 1: unstable, missed."""
    spec, p = [], []
    # r0/1 — before the onset: held (stability) with low p, then an early alarm in grasping (not held: not early)
    for t, ph, pr in [(O - 3000 * MS, "grasping", 0.95), (O - 1000 * MS, "pose", 0.1), (O - 100 * MS, "stability", 0.2),
                      (O + 33 * MS, "stability", 0.4), (O + 66 * MS, "stability", 0.7), (O + 99 * MS, "stability", 0.9),
                      (O + 1500 * MS, "stability", 0.99)]:  # the last one is past A: never a detection
        spec.append((1, 1, O, t, ph))
        p.append(pr)
    # r0/2 — stable: alarms outside the held phases don't count, one held window at 0.6
    for t, ph, pr in [(0, "grasping", 0.99), (1000 * MS, "pose", 0.3), (2000 * MS, "stability", 0.6),
                      (3000 * MS, "retract", 0.99), (3500 * MS, "release", 0.99)]:
        spec.append((2, 0, None, t, ph))
        p.append(pr)
    # r1/1 — same episode number on another robot: unstable, an early alarm (pose), never above 0.5 after
    for t, ph, pr in [(O - 500 * MS, "pose", 0.8), (O + 33 * MS, "stability", 0.3), (O + 500 * MS, "stability", 0.45)]:
        spec.append((1, 1, O, t, ph))
        p.append(pr)
    robots = ["r0"] * 12 + ["r1"] * 3
    it = iter(robots)
    ds = rows(spec, robot_of=lambda _: next(it))
    # Shuffle the rows: the metrics must order each episode by end_ns themselves.
    perm = np.random.default_rng(0).permutation(len(ds))
    return ds.select(perm), np.array(p)[perm]


def test_event_metrics_by_hand():
    ds, p = _episode_rows()
    m = event_metrics(ds, p, 0.5)
    assert m["episodes"] == {"unstable": 2, "stable": 1, "skipped_unknown_onset": 0}
    assert m["detected"] == 1 and m["detection_rate"] == 0.5
    assert m["latency_ms"]["p50"] == pytest.approx(66.0) and m["latency_ms"]["mean"] == pytest.approx(66.0)
    assert m["early"] == 1 and m["early_alarm_rate"] == 0.5  # r1's pose alarm; r0's grasping alarm is not held
    assert m["false_alarms"] == 1 and m["false_alarm_rate"] == 1.0  # the held 0.6
    assert m["thr"] == 0.5

    m = event_metrics(ds, p, 0.65)
    assert m["false_alarms"] == 0 and m["false_alarm_rate"] == 0.0  # 0.99s in grasping/retract/release don't count
    assert m["detected"] == 1 and m["latency_ms"]["p50"] == pytest.approx(66.0)

    m = event_metrics(ds, p, 0.25)
    assert m["detected"] == 2  # r1 detected at +33 ms (0.3), r0 at +33 ms (0.4)
    assert m["latency_ms"]["p50"] == pytest.approx(33.0)
    assert m["early"] == 1  # r1's 0.8 in pose; r0's 0.2 before the onset stays below

    m = event_metrics(ds, p, 0.995)
    assert m["detected"] == 0 and m["latency_ms"]["p50"] is None and m["detection_rate"] == 0.0


def test_event_metrics_ignore_decision_windows_and_work_on_the_onset_form():
    ds, p = _episode_rows()
    full = event_metrics(ds, p, 0.5)
    # The onset form drops the excluded window (t = O + 1.5 s): nothing changes.
    labels, keep = onset_labels(ds)
    sub = onset_dataset(ds)
    assert event_metrics(sub, p[keep], 0.5) == full
    # A decision window with p = 1 in a stable episode is not a sliding window: no false alarm from it.
    ds.meta["kind"] = ds.meta["kind"].copy()
    i = int(np.flatnonzero((ds.meta["episode"] == 2) & (ds.meta["phase"] == "pose"))[0])
    ds.meta["kind"][i] = "decision"
    q = p.copy()
    q[i] = 1.0
    assert event_metrics(ds, q, 0.65)["false_alarms"] == 0


def test_choose_threshold_maximises_detection_under_the_false_alarm_bound():
    ds, p = _episode_rows()
    thr, info = choose_threshold(ds, p)
    # Detecting both unstable episodes needs thr <= 0.4, where the stable one (held max 0.6) false-alarms;
    # with thr in (0.6, 0.9] one is detected without any false alarm.
    assert 0.6 < thr <= 0.9 and info["constraint_met"]
    assert info["val_detection_rate"] == 0.5 and info["val_false_alarm_rate"] == 0.0
    assert info["tied_range"] == [pytest.approx(0.601), pytest.approx(0.9)]
    # Infeasible bound: the fallback minimises false alarms.
    thr2, info2 = choose_threshold(ds, p, max_false_alarm=-1.0)
    assert not info2["constraint_met"] and info2["val_false_alarm_rate"] == 0.0 and thr2 > 0.6


def test_auroc_and_average_precision():
    y = np.array([0, 0, 1, 1])
    s = np.array([0.1, 0.4, 0.35, 0.8])
    assert auroc(y, s) == pytest.approx(0.75)
    assert auroc(y, np.array([0.5, 0.5, 0.5, 0.5])) == pytest.approx(0.5)
    assert auroc(np.zeros(3), np.ones(3)) is None
    # ranking 0.8(+), 0.4(−), 0.35(+), 0.1(−): AP = (1/1 + 2/3) / 2
    assert average_precision(y, s) == pytest.approx((1 + 2 / 3) / 2)


def test_export_writes_task_keys_only_when_asked(tmp_path, monkeypatch):
    import onnx
    from onnx import TensorProto, helper

    from temu_models import export as export_mod
    from test_recipes import synthetic

    def fake_onnx(model, example, path):  # the graph is not under test here: only the metadata
        g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
        onnx.save(helper.make_model(g), str(path))

    monkeypatch.setattr(export_mod, "_export_onnx", fake_onnx)
    monkeypatch.setattr(export_mod, "parity", lambda *a, **k: 0.0)

    class M(torch.nn.Module):
        modalities = ["ft"]

    ds = synthetic(n=20)
    export_mod.export(M(), ds, tmp_path / "plain.onnx", name="n", version="v")
    meta = read_metadata(tmp_path / "plain.onnx")
    assert "temu.task" not in meta and "temu.alert_threshold" not in meta and meta["temu.model_name"] == "n"
    export_mod.export(M(), ds, tmp_path / "onset.onnx", name="n", version="v", task="onset", alert_threshold=0.25,
                      extra_metadata={"temu.note": "x"})
    meta = read_metadata(tmp_path / "onset.onnx")
    assert meta["temu.task"] == "onset" and meta["temu.alert_threshold"] == "0.250000" and meta["temu.note"] == "x"
    for bad in (0.0, 1.0, 0.9999999):
        with pytest.raises(ValueError, match="alert_threshold"):
            export_mod.export(M(), ds, tmp_path / "bad.onnx", name="n", version="v", alert_threshold=bad)
    with pytest.raises(ValueError, match="temu.task"):
        export_mod.export(M(), ds, tmp_path / "bad.onnx", name="n", version="v", extra_metadata={"temu.task": "x"})


# ----------------------------------------------------------------------------- a dataset folder


def _fixed(values: np.ndarray, width: int, typ) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.ravel(), type=typ), width)


def write_dataset(root: Path, episodes: int = 24, frame_ms: int = 100, seed: int = 0, with_phase: bool = True) -> Path:
    """A `temu dataset build --sliding` folder with the onset spec: two robots, episodes of 5 phases
    (grasping 1 s, pose 1 s, stability 2 s, retract 0.5 s, release 0.3 s), one sliding window per
    `frame_ms`, half the episodes of each object unstable with the onset 0.5 s into stability; tactile
    carries the slip (a contact shift from the onset on); six objects split 4/1/1 (train/val/test)."""
    rng = np.random.default_rng(seed)
    spec = json.loads(SPEC.read_text())
    T = spec["timesteps"]
    shapes = {"tactile": [T, 3, 16, 16], "ft": [T, 3, 6]}
    objects = ["a", "b", "c", "d", "e", "f"]
    split_of = {"a": "train", "b": "train", "c": "train", "d": "train", "e": "val", "f": "test"}
    phases = [("grasping", 1000), ("pose", 1000), ("stability", 2000), ("retract", 500), ("release", 300)]
    cols: dict[str, list] = {k: [] for k in ("robot", "episode", "end_ns", "kind", "label", "object", "pose",
                                           "force_level_n", "slip_onset_ns", "time_to_onset_ns", "phase",
                                           "oracle_p_unstable", "split_random", "split_objects", "split_poses",
                                           "reference_found", "dropped_non_finite")}
    tac, ftv = [], []
    for i in range(episodes):
        robot = f"robot-{i % 2}"
        ep = i // 2
        obj = objects[i % len(objects)]
        unstable = (i // len(objects)) % 2 == 0
        start = 100_000 * MS * i
        bounds, s = [], start
        for name, dur in phases:
            bounds.append((name, s, s + dur * MS))
            s += dur * MS
        stab = bounds[2][1]
        onset = stab + 500 * MS if unstable else None
        for t in range(start + 500 * MS, s, frame_ms * MS):
            end = t + 1
            phase = next(name for name, a, b in bounds if a <= t < b)
            x = rng.normal(0, 0.1, size=shapes["tactile"]).astype(np.float32)
            if onset is not None and t >= onset:
                x[-3:, 0] += 1.0  # the last frames show the slip
            tac.append(x)
            ftv.append(rng.normal(0, 1, size=shapes["ft"]).astype(np.float32))
            cols["robot"].append(robot)
            cols["episode"].append(ep)
            cols["end_ns"].append(end)
            cols["kind"].append("sliding")
            cols["label"].append(int(unstable))
            cols["object"].append(obj)
            cols["pose"].append(i % 4)
            cols["force_level_n"].append(10.0)
            cols["slip_onset_ns"].append(onset)
            cols["time_to_onset_ns"].append(None if onset is None else onset - end)
            cols["phase"].append(phase)
            cols["oracle_p_unstable"].append(None)
            cols["split_random"].append(split_of[obj])
            cols["split_objects"].append(split_of[obj])
            cols["split_poses"].append(split_of[obj])
            cols["reference_found"].append(True)
            cols["dropped_non_finite"].append(0)
    types = {"robot": pa.utf8(), "episode": pa.uint64(), "end_ns": pa.int64(), "kind": pa.utf8(), "label": pa.uint8(),
             "object": pa.utf8(), "pose": pa.uint8(), "force_level_n": pa.float32(), "slip_onset_ns": pa.int64(),
             "time_to_onset_ns": pa.int64(), "phase": pa.utf8(), "oracle_p_unstable": pa.float32(),
             "split_random": pa.utf8(), "split_objects": pa.utf8(), "split_poses": pa.utf8(),
             "reference_found": pa.bool_(), "dropped_non_finite": pa.uint32()}
    if not with_phase:
        del cols["phase"], cols["time_to_onset_ns"]
    arrays = {k: pa.array(v, type=types[k]) for k, v in cols.items()}
    n = len(cols["robot"])
    for name, x in (("tactile", np.stack(tac)), ("ft", np.stack(ftv))):
        arrays[name] = _fixed(x, int(np.prod(shapes[name])), pa.float32())
        arrays[f"{name}_mask"] = _fixed(np.ones((n, T), np.uint8), T, pa.uint8())
    (root / "windows").mkdir(parents=True)
    pq.write_table(pa.table(arrays), root / "windows" / "part-000000.parquet")
    spec["normalization"] = {"ft": {"mean": [0.0] * 6, "std": [1.0] * 6}}
    (root / "spec.json").write_text(json.dumps(spec))
    info = {"format": "temu-dataset", "version": 1, "archive": "/synthetic",
            "archive_source": {"seed": 0, "robots": 2, "episodes_per_robot": episodes // 2}, "seed": 0,
            "spec_id": "00112233aabbccdd", "inputs": shapes, "summary": {"windows": n}}
    (root / "dataset.json").write_text(json.dumps(info))
    return root


def test_load_reads_phase_and_time_to_onset_when_present(tmp_path):
    ds = data.load(write_dataset(tmp_path / "new", episodes=12), kinds=("sliding",))
    assert set(np.unique(ds.meta["phase"])) == {"grasping", "pose", "stability", "retract", "release"}
    known = np.array([v is not None for v in ds.meta["slip_onset_ns"]])
    tto = ds.meta["time_to_onset_ns"]
    assert all(tto[i] == ds.meta["slip_onset_ns"][i] - ds.meta["end_ns"][i] for i in np.flatnonzero(known))
    assert all(tto[i] is None for i in np.flatnonzero(~known))
    old = data.load(write_dataset(tmp_path / "old", episodes=12, with_phase=False), kinds=("sliding",))
    assert "phase" not in old.meta and "time_to_onset_ns" not in old.meta and len(old) == len(ds)


def test_onset_command_end_to_end(tmp_path):
    root = write_dataset(tmp_path / "ds")
    out = tmp_path / "onset"
    out.mkdir()
    # OUT/run.json is the config used when present (here: a small batch); --iterations overrides it.
    cfg = cli.onset_run_config(10)
    cfg.train.batch_size = 32
    (out / "run.json").write_text(json.dumps(asdict(cfg)))
    rc = cli.main(["onset", "--dataset", str(root), "--out", str(out), "--iterations", "4", "--no-progress"])
    assert rc == 0
    used = json.loads((out / "run.json").read_text())
    assert used["train"]["iterations"] == 4 and used["train"]["batch_size"] == 32
    assert used["model"]["modalities"] == ["tactile", "ft"]

    meta = read_metadata(out / "temu-onset.onnx")
    assert meta["temu.task"] == "onset"
    thr = float(meta["temu.alert_threshold"])
    assert 0.0 < thr < 1.0 and meta["temu.alert_threshold"] == f"{thr:.6f}"
    assert json.loads(meta["temu.modalities"]) == ["tactile", "ft"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["threshold"]["thr"] == thr and metrics["test"]["events"]["thr"] == thr
    assert metrics["test"]["events"]["episodes"]["unstable"] > 0 and metrics["test"]["events"]["episodes"]["stable"] > 0
    w = metrics["test"]["windows"]
    assert w["tp"] + w["fp"] + w["tn"] + w["fn"] == w["n"] and w["positives"] > 0
    assert json.loads(meta["temu.test_metrics"])["threshold"]["thr"] == thr
    card = (out / "MODEL_CARD.md").read_text()
    assert "slip-onset" in card and f"{thr:.6f}" in card and "simulator" in card

    sess = ort.InferenceSession(str(out / "temu-onset.onnx"), providers=["CPUExecutionProvider"])
    shapes = json.loads(meta["temu.input_shapes"])
    rng = np.random.default_rng(0)
    feeds = {}
    for m, shape in shapes.items():
        feeds[m] = rng.random((3, *shape), dtype=np.float32)
        feeds[f"{m}_mask"] = np.ones((3, shape[0]), np.float32)
    slip, probes = sess.run(["slip_logit", "probe_logits"], feeds)
    assert slip.shape == (3,) and probes.shape == (3, 2) and np.isfinite(slip).all()


def test_onset_command_refuses_a_dataset_without_phase(tmp_path, capsys):
    root = write_dataset(tmp_path / "old", episodes=6, with_phase=False)
    assert cli.main(["onset", "--dataset", str(root), "--out", str(tmp_path / "o"), "--iterations", "1"]) == 2
    assert "phase" in capsys.readouterr().err
