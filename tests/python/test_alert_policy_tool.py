"""`models/tools/alert_policy.py`, the tool that chooses the alert policy's defaults: it scores a sliding dataset
robot by robot (what lets it use validation sets too large to hold as float32 at once) with exactly the scores a
whole load gives, keeps them for the next run, and replays the service's policy for each arming choice."""

import json
import os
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
    subprocess.run([TEMU, "sim", "--robots", "3", "--episodes", "4", "--seed", "11", "--out", str(archive)], check=True)
    assert alert_policy.main(["--archive", str(archive), "--model", str(MODEL), "--out", str(work), "--temu", TEMU]) == 0
    return archive, work


def test_robot_by_robot_scores_are_the_whole_datasets_and_are_reused(chosen):
    archive, work = chosen
    z = dict(np.load(work / "scores.npz"))
    whole = data.load(work / "dataset", kinds=("sliding",), with_hash=False)
    assert len(set(whole.meta["robot"])) == 3
    p = onnx_p(MODEL, whole)
    got = {(r, int(e), int(t)): q for r, e, t, q in zip(z["robot"], z["episode"], z["end_ns"], z["p"])}
    want = {(r, int(e), int(t)): q for r, e, t, q in zip(whole.meta["robot"], whole.meta["episode"], whole.meta["end_ns"], p)}
    assert got.keys() == want.keys() and len(got) == len(z["p"])
    assert max(abs(got[k] - want[k]) for k in want) < 1e-6
    # A second run reads them back instead of scoring again.
    before = (work / "scores.npz").stat().st_mtime_ns
    assert alert_policy.main(["--archive", str(archive), "--model", str(MODEL), "--out", str(work), "--temu", TEMU]) == 0
    assert (work / "scores.npz").stat().st_mtime_ns == before


def test_every_arming_choice_is_replayed_and_the_choice_keeps_to_the_false_alarm_limit(chosen):
    _, work = chosen
    r = json.loads((work / "alert_policy.json").read_text())
    arms = {tuple(x["arm_phases"]) for x in r["rows"]}
    assert arms == {("pose",), ("pose", "stability")}
    for x in r["rows"]:
        assert x["stable"] + x["unstable"] > 0 and x["stable_alerted"] <= x["stable"] and x["unstable_alerted"] <= x["unstable"]
    c = r["choice"]
    assert c is not None and c["stable_alerted"] <= r["max_false"] * c["stable"]
    assert all(x["unstable_alerted"] <= c["unstable_alerted"] for x in r["rows"] if x["stable_alerted"] <= r["max_false"] * x["stable"])
    assert isinstance(r["separation"], list)


def test_arming_only_in_pose_ignores_what_the_shake_windows_say():
    """Two episodes: the unstable one's p is high in pose, the stable one's only during the shake."""
    ph = np.array(["pose"] * 4 + ["stability"] * 6)
    unstable = (True, np.array([0.9] * 4 + [0.1] * 6), ph)
    stable = (False, np.array([0.1] * 4 + [0.9] * 6), ph)
    rows = alert_policy.sweep([unstable, stable], [0.5], [3])
    by = {tuple(x["arm_phases"]): (x["unstable_alerted"], x["stable_alerted"]) for x in rows}
    assert by == {("pose",): (1, 0), ("pose", "stability"): (1, 1)}
    assert alert_policy.choose(rows, 0.1)["arm_phases"] == ["pose"]
    # A streak longer than the pose phase never fires there.
    assert alert_policy.sweep([unstable], [0.5], [5], arm_sets=(("pose",),))[0]["unstable_alerted"] == 0
    # Separation per window, counted from the first stability window: perfect in pose, inverted in the shake.
    sep = {s["position"]: s["auc"] for s in alert_policy.separation([unstable, stable], min_n=1)}
    assert sep == {**{d: 1.0 for d in range(-4, 0)}, **{d: 0.0 for d in range(0, 6)}}


def test_episodes_are_put_in_window_order():
    z = {"robot": np.array(["r1", "r0", "r1", "r0"]), "episode": np.array([2, 2, 2, 2]),
         "end_ns": np.array([20, 10, 10, 20]), "p": np.array([0.4, 0.1, 0.3, 0.2]),
         "phase": np.array(["stability", "pose", "pose", "stability"]), "label": np.array([1.0, 0.0, 1.0, 0.0])}
    eps = alert_policy.episodes(z)
    assert [(u, p.tolist(), ph.tolist()) for u, p, ph in eps] == [
        (False, [0.1, 0.2], ["pose", "stability"]), (True, [0.3, 0.4], ["pose", "stability"])]
