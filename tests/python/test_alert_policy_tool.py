"""`models/tools/alert_policy.py`, the tool that chooses the alert policy's defaults: it scores a sliding dataset
robot by robot (what lets it use validation sets too large to hold as float32 at once) with the scores a whole
load gives, keeps them for the next run of the same model, and replays the service's policy for each arming."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
TEMU = os.environ.get("TEMU_BIN", "temu")
MODEL = ROOT / "models" / "default" / "temu-default.onnx"
sys.path.insert(0, str(ROOT / "models" / "tools"))
sys.path.insert(0, str(ROOT / "models"))

import alert_policy  # noqa: E402
from model_scoring import onnx_p  # noqa: E402
from temu_models import data  # noqa: E402


@pytest.fixture(scope="module")
def chosen(tmp_path_factory):
    root = tmp_path_factory.mktemp("alert_policy")
    archive, work = root / "archive", root / "work"
    model = root / "model.onnx"
    shutil.copy(MODEL, model)
    subprocess.run([TEMU, "sim", "--robots", "3", "--episodes", "4", "--seed", "11", "--out", str(archive)], check=True)
    assert alert_policy.main(["--archive", str(archive), "--model", str(model), "--out", str(work), "--temu", TEMU]) == 0
    return archive, work, model


def test_robot_by_robot_scores_are_the_whole_datasets_and_are_reused_only_for_the_same_model(chosen, monkeypatch):
    archive, work, model = chosen
    z = dict(np.load(work / "scores.npz"))
    whole = data.load(work / "dataset", kinds=("sliding",), with_hash=False)
    assert len(set(whole.meta["robot"])) == 3
    p = onnx_p(model, whole)
    got = {(r, int(e), int(t)): q for r, e, t, q in zip(z["robot"], z["episode"], z["end_ns"], z["p"])}
    want = {(r, int(e), int(t)): q for r, e, t, q in zip(whole.meta["robot"], whole.meta["episode"], whole.meta["end_ns"], p)}
    assert got.keys() == want.keys() and len(got) == len(z["p"])
    assert max(abs(got[k] - want[k]) for k in want) < 1e-6
    assert z["reference_found"].dtype == bool and len(z["reference_found"]) == len(z["p"])
    # A second run reads them back instead of scoring again ...
    def no_scoring(*a, **k):
        raise AssertionError("scored again")

    monkeypatch.setattr(alert_policy, "onnx_p", no_scoring)
    assert alert_policy.main(["--archive", str(archive), "--model", str(model), "--out", str(work), "--temu", TEMU]) == 0
    # ... but not for another model file at the same path (a model retrained in place).
    stale = model.read_bytes()
    model.write_bytes(stale[:-1] + bytes([stale[-1] ^ 1]))
    try:
        with pytest.raises((AssertionError, subprocess.CalledProcessError)):
            alert_policy.window_scores(archive, model, work, TEMU)
    finally:
        model.write_bytes(stale)
    # Nor for another archive into the same folder.
    with pytest.raises(SystemExit, match="was built from"):
        alert_policy.window_scores(archive.parent / "another", model, work, TEMU)


def test_every_arming_is_replayed_and_each_choice_keeps_to_the_false_alarm_limit(chosen):
    _, work, _ = chosen
    r = json.loads((work / "alert_policy.json").read_text())
    arms = {(x["arming"], tuple(x["arm_phases"])) for x in r["rows"]}
    assert arms == {("events", ("pose",)), ("events", ("pose", "stability")), ("reference", ())}
    for x in r["rows"]:
        assert x["stable"] + x["unstable"] > 0 and x["stable_alerted"] <= x["stable"] and x["unstable_alerted"] <= x["unstable"]
    for key, arming in (("choice", "events"), ("choice_without_events", "reference")):
        c = r[key]
        ok = [x for x in r["rows"] if x["arming"] == arming and x["stable_alerted"] <= r["max_false"] * x["stable"]]
        if not ok:
            assert c is None
            continue
        assert c in ok and c["arming"] == arming
        assert all(x["unstable_alerted"] <= c["unstable_alerted"] for x in ok), "none within the limit alerts more"
    # Per-window separation over the real scores: windows before and after the first stability window.
    eps = alert_policy.episodes(dict(np.load(work / "scores.npz")))
    pos = [s["position"] for s in alert_policy.separation(eps, min_n=1)]
    assert pos and min(pos) < 0 <= max(pos)


def test_arming_only_in_pose_ignores_what_the_shake_windows_say():
    """Two episodes: the unstable one's p is high in pose, the stable one's only during the shake."""
    ph = np.array(["pose"] * 4 + ["stability"] * 6)
    ref = np.ones(10, bool)
    unstable = (True, np.array([0.9] * 4 + [0.1] * 6), ph, ref)
    stable = (False, np.array([0.1] * 4 + [0.9] * 6), ph, ref)
    rows = alert_policy.sweep([unstable, stable], [0.5], [3])
    by = {(x["arming"], tuple(x["arm_phases"])): (x["unstable_alerted"], x["stable_alerted"]) for x in rows}
    assert by == {("events", ("pose",)): (1, 0), ("events", ("pose", "stability")): (1, 1), ("reference", ()): (1, 1)}
    assert alert_policy.choose(rows, 0.1)["arm_phases"] == ["pose"]
    assert alert_policy.choose(rows, 0.1, arming="reference") is None, "without events the stable one alerts too"
    # A streak longer than the pose phase never fires there.
    assert alert_policy.sweep([unstable], [0.5], [5], arm_sets=(("pose",),), without_events=False)[0]["unstable_alerted"] == 0
    # Separation per window, counted from the first stability window: perfect in pose, inverted in the shake.
    sep = {s["position"]: s["auc"] for s in alert_policy.separation([unstable, stable], min_n=1)}
    assert sep == {**{d: 1.0 for d in range(-4, 0)}, **{d: 0.0 for d in range(0, 6)}}


def test_ties_go_to_fewer_arming_phases_then_fewer_windows_then_the_lower_threshold():
    row = lambda arm, t, k, st=1, un=5: {"arming": "events", "arm_phases": arm, "threshold": t, "consecutive": k,  # noqa: E731
                                         "stable_alerted": st, "stable": 20, "unstable_alerted": un, "unstable": 10}
    rows = [row(["pose", "stability"], 0.3, 1), row(["pose"], 0.5, 2), row(["pose"], 0.4, 2), row(["pose"], 0.3, 3),
            row(["pose"], 0.9, 1, st=3, un=9)]
    assert alert_policy.choose(rows, 0.1) == row(["pose"], 0.4, 2), "9 unstable needs 3 of 20 stable: over 10 %"
    assert alert_policy.choose(rows, 0.2)["unstable_alerted"] == 9


def test_episodes_are_put_in_window_order():
    z = {"robot": np.array(["r1", "r0", "r1", "r0"]), "episode": np.array([2, 2, 2, 2]),
         "end_ns": np.array([20, 10, 10, 20]), "p": np.array([0.4, 0.1, 0.3, 0.2]),
         "phase": np.array(["stability", "pose", "pose", "stability"]), "reference_found": np.array([True, False, True, True]),
         "label": np.array([1.0, 0.0, 1.0, 0.0])}
    eps = alert_policy.episodes(z)
    assert [(u, p.tolist(), ph.tolist(), ref.tolist()) for u, p, ph, ref in eps] == [
        (False, [0.1, 0.2], ["pose", "stability"], [False, True]), (True, [0.3, 0.4], ["pose", "stability"], [True, True])]


def test_lead_times_of_the_live_alerts():
    import live_vs_offline

    lt = live_vs_offline._lead_times([2.0, None, 0.5, -1.0, 3.0])
    assert lt == {"alerted": 5, "with_onset": 4, "before_onset": 3, "median": 1.25, "p10": pytest.approx(-0.55)}
    assert "3 were alerted before it" in live_vs_offline._lead_sentence(lt)
    assert live_vs_offline._lead_sentence(live_vs_offline._lead_times([None])) == ""
