"""The metrics service's Rerun output, read back with Rerun's own tools (the pinned `rerun-sdk` wheel, the same
0.36.3 as the Rust crate): `rerun rrd verify`, the SDK's `RrdReader` for the entities, values and the blueprint.

- `temu demo` (both models, 3 robots, 4× real time): the recording has every robot's series, one alert marker per
  alert and one slipping marker per slipping alert the summary counts (each at its alert's p), the thresholds, the
  probes, the tactile frames, readable alert lines and the summary; its blueprint has the fleet row and one row per
  robot, each view on the right entities.
- `temu metrics --rerun-serve`: the hosted web viewer answers over HTTP (its page and Wasm), and the recording
  streams over gRPC to a `rerun` client that saves what it receives.
- `temu metrics --rrd-rotate-s`: the recording is split into files that each verify and each carry the blueprint.
"""

import json
import os
import re
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import pyarrow as pa
import pytest
from rerun.experimental import RrdReader

from ros2_kit import ROOT, TEMU, Router, Service, free_port, wait_until

RERUN = str(Path(sys.executable).parent / "rerun")
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


def verify(path: Path):
    r = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, env=ENV, timeout=120)
    assert r.returncode == 0, f"rerun rrd verify {path}:\n{r.stdout}\n{r.stderr}"


def columns(rb) -> dict:
    """A record batch as lists; times (nanosecond timestamps and durations) as integer nanoseconds."""
    def col(f):
        c = rb.column(f.name)
        return c.cast(pa.int64()).to_pylist() if pa.types.is_temporal(f.type) else c.to_pylist()
    return {f.name: col(f) for f in rb.schema}


def read(path: Path):
    """entity → [columns as lists] of the first recording; name → view of the last blueprint sent."""
    reader = RrdReader(str(path))
    rows = {}
    for c in reader.stream():
        rb = c.to_record_batch()
        rows.setdefault(c.entity_path, []).append(columns(rb))
    # A blueprint is sent again whenever a robot appears; the viewer shows the last one sent.
    latest, views = -1, {}
    for store in reader.blueprints():
        chunks = [columns(c.to_record_batch()) | {"entity": c.entity_path} for c in reader.stream(store=store)]
        sent = max((t for cols in chunks for t in cols.get("log_time", [])), default=-1)
        if sent > latest:
            latest, last = sent, chunks
    if latest >= 0:
        contents = {}
        for cols in last:
            if "ViewBlueprint:display_name" in cols:
                views[cols["entity"]] = {"name": cols["ViewBlueprint:display_name"][-1][0],
                                         "class": cols["ViewBlueprint:class_identifier"][-1][0]}
            if "ViewContents:query" in cols:
                contents[cols["entity"].removesuffix("/ViewContents")] = cols["ViewContents:query"][-1]
        for path_, v in views.items():
            v["contents"] = contents.get(path_, [])
    return rows, {v["name"]: v for v in views.values()}


def values(rows, entity: str, column: str):
    """Every value of `column` logged on `entity` (temporal rows; the static style rows have no such column)."""
    out = []
    for batch in rows.get(entity, []):
        if column in batch and "sensor_time" in batch:
            for v in batch[column]:
                if v is not None:
                    out.extend(v if isinstance(v, list) else [v])
    return out


def test_demo_recording_reads_back_with_rerun_tools(tmp_path):
    out = tmp_path / "demo"
    robots = ["r0", "r1", "r2"]
    r = subprocess.run([TEMU, "demo", "--robots", str(len(robots)), "--duration", "40", "--rate", "4", "--seed", "5",
                        "--no-record", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    check_demo_recording(out, robots)


def check_demo_recording(out: Path, robots: list):
    summary = json.loads((out / "summary.json").read_text())
    rrd = out / "metrics.rrd"
    verify(rrd)
    rows, views = read(rrd)

    for robot in robots:
        base = f"/robots/{robot}"
        for e in ["p_slip", "threshold/decision", "probe/tactile", "probe/rgb", "degraded", "events", "tactile"]:
            assert f"{base}/{e}" in rows, f"no {base}/{e} in {sorted(rows)}"
        p = values(rows, f"{base}/p_slip", "Scalars:scalars")
        assert p and all(0.0 <= x <= 1.0 for x in p), p[:10]
        assert set(values(rows, f"{base}/threshold/decision", "Scalars:scalars")) == {summary["decision_threshold"]}
        assert values(rows, f"{base}/tactile", "Image:buffer"), "tactile frames"
    # One marker per alert the metrics service counted, each at its alert's p (above the alert threshold).
    alerts = [v for robot in robots for v in values(rows, f"/robots/{robot}/alert", "Scalars:scalars")]
    slipping = [v for robot in robots for v in values(rows, f"/robots/{robot}/slipping", "Scalars:scalars")]
    assert summary["alerts"] > 0 and summary["slipping_alerts"] > 0, summary
    assert len(alerts) == summary["alerts"] and len(slipping) == summary["slipping_alerts"], (len(alerts), len(slipping), summary)
    thresholds = [v for robot in robots for v in values(rows, f"/robots/{robot}/threshold/alert", "Scalars:scalars")]
    assert thresholds and all(a >= min(thresholds) for a in alerts), (alerts, thresholds)
    lines = [t for robot in robots for t in values(rows, f"/robots/{robot}/alerts", "TextLog:text")]
    assert len(lines) == summary["alerts"] + summary["slipping_alerts"]
    for t in lines:
        assert re.fullmatch(r"(SLIP ALERT episode (\d+|-): p_slip \d\.\d{3} ≥ \d\.\d\d for \d+ windows"
                            r"|SLIPPING episode (\d+|-): p_slipping \d\.\d{3} ≥ \d\.\d\d at frame t=[\d.]+ s)( \(degraded: .*\))?", t), t
    doc = [t for b in rows.get("/summary", []) for t in b.get("TextDocument:text", [])]  # static: no timeline
    assert any("decision point" in str(d) for d in doc), doc

    # The blueprint: a fleet row, then one row per robot with its views on its entities.
    for name in ["fleet: p_slip", "fleet: alerts", "summary"]:
        assert name in views, sorted(views)
    assert set(views["fleet: p_slip"]["contents"]) == {f"+ /robots/{r}/p_slip" for r in robots}
    for robot in robots:
        p = views[f"{robot}: p_slip, thresholds, alerts"]
        assert p["class"] == "TimeSeries"
        assert set(p["contents"]) == {f"+ /robots/{robot}/{e}" for e in ["p_slip", "threshold/**", "alert", "slipping"]}
        assert views[f"{robot}: tactile"]["class"] == "2D"
        assert views[f"{robot}: log"]["class"] == "TextLog"
        assert f"+ /robots/{robot}/probe/**" in views[f"{robot}: probes, imputed modalities"]["contents"]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the live copy, read while it is written
def test_web_viewer_and_rotation(tmp_path):
    router = Router()
    web, grpc = free_port(), free_port()
    procs = []
    try:
        # The hosted web viewer, and a second metrics service writing rotated files.
        served = Service(["metrics", "--rerun-serve", f"127.0.0.1:{web}", "--rerun-grpc-port", str(grpc), "--no-prometheus",
                          *router.client_args()], tmp_path / "served.log")
        procs.append(served)
        rotated = Service(["metrics", "--rrd", str(tmp_path / "m.rrd"), "--rrd-rotate-s", "2", "--no-prometheus",
                           *router.client_args()], tmp_path / "rotated.log")
        procs.append(rotated)
        wait_until(lambda: "Rerun web viewer" in (tmp_path / "served.log").read_text() or not served.alive(), 60, "the web viewer")
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert r.status == 200 and b"re_viewer" in r.read()
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/re_viewer_bg.wasm", timeout=30) as r:
            assert r.status == 200 and r.read(4) == b"\0asm"
        # A viewer-side client: the rerun CLI reads the gRPC stream and saves what it gets.
        live = tmp_path / "live.rrd"
        saver = subprocess.Popen([RERUN, f"rerun+http://127.0.0.1:{grpc}/proxy", "--save", str(live)], env=ENV,
                                 stdout=subprocess.DEVNULL, stderr=open(tmp_path / "saver.log", "w"))
        model = ROOT / "models/default/temu-default.onnx"
        spec = tmp_path / "spec.json"
        spec.write_text(subprocess.run([TEMU, "model", "spec", str(model)], capture_output=True, text=True, check=True).stdout)
        for args, name in [(["window", "--spec", str(spec)], "window"), (["infer", "--model", str(model)], "infer"),
                           (["ingest", "--robots", "2", "--seed", "2", "--rate", "4"], "ingest")]:
            procs.append(Service([*args, *router.client_args()], tmp_path / f"{name}.log"))
        # Until the live copy holds predictions of both robots and the rotated recording has moved on to a third file.
        def live_has_both():
            if not live.exists() or live.stat().st_size == 0:
                return False
            try:
                rows = {c.entity_path for c in RrdReader(str(live)).stream()}
            except Exception:  # noqa: BLE001 — a file still being written may end mid-chunk
                return False
            return {"/robots/r0/p_slip", "/robots/r1/p_slip"} <= rows
        wait_until(live_has_both, 180, "the live stream to reach the saving client", every=1)
        wait_until(lambda: (tmp_path / "m.2.rrd").exists(), 120, "the recording to rotate twice", every=0.5)
        saver.send_signal(signal.SIGINT)
        saver.wait(30)
        for p in reversed(procs):
            p.stop()
        procs.clear()
        files = sorted(tmp_path.glob("m*.rrd"), key=lambda p: int(p.stem.split(".")[1]) if "." in p.stem else 0)
        assert [f.name for f in files[:3]] == ["m.rrd", "m.1.rrd", "m.2.rrd"], files
        for f in files:
            verify(f)
        # Every file after the first robots appeared carries their rows in its blueprint and their series styles.
        later = [f for f in files[1:] if "/robots/r0/p_slip" in read(f)[0]]
        assert later, "predictions reached the rotated files"
        for f in later:
            rows, views = read(f)
            assert "r0: p_slip, thresholds, alerts" in views and "fleet: p_slip" in views, (f, sorted(views))
            assert any("SeriesLines:names" in b for b in rows["/robots/r0/p_slip"]), f"{f}: the series style is in the file"
    finally:
        for p in procs:
            p.proc.kill()
        router.stop()
