"""deploy/examples/alerts.py, the Python alert subscriber, against a real `temu router`: it connects as a
client, prints a schema-valid alert, skips what is not a v1 alert, and exits after --count alerts."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[2]
TEMU = os.environ.get("TEMU_BIN", str(Path.home() / ".cache/temu/target/release/temu"))
SCHEMA = json.loads((ROOT / "schemas/json/slip_alert.schema.json").read_text())
SLIPPING_SCHEMA = json.loads((ROOT / "schemas/json/slipping_alert.schema.json").read_text())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def alert(robot: str) -> dict:
    return {"format": "temu-slip-alert", "version": 1, "robot": robot, "episode": 3, "window_end_ns": 5_500_000_000,
            "p_slip": 0.91, "threshold": 0.7, "consecutive": 3, "model": "temu-default-bottleneck@1.1.0#0123456789abcdef",
            "degraded": ["tactile"], "latency_ms": 7.5,
            "timing": {"sample_stamp_ns": 0, "sample_rx_unix_ns": 1, "window_tx_unix_ns": 2, "window_rx_unix_ns": 3,
                       "infer_start_unix_ns": 4, "infer_end_unix_ns": 5, "batch_size": 1},
            "published_unix_ns": 6}


def slipping(robot: str) -> dict:
    return {"format": "temu-slipping-alert", "version": 1, "robot": robot, "episode": 3, "phase": "stability",
            "frame_stamp_ns": 5_533_333_332, "window_end_ns": 5_533_333_333, "p_slipping": 0.97, "threshold": 0.5,
            "model": "temu-onset@0.1.0#0123456789abcdef", "degraded": [], "latency_ms": 2.5,
            "timing": alert(robot)["timing"], "published_unix_ns": 6}


@pytest.fixture()
def router():
    port = free_port()
    p = subprocess.Popen([TEMU, "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 10
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            assert time.time() < deadline, "router never listened"
            time.sleep(0.05)
    yield port
    p.terminate()
    p.wait(10)


def test_the_example_alert_matches_the_schema_keys():
    a = alert("r1")
    assert sorted(a) == sorted(SCHEMA["required"]) and sorted(a["timing"]) == sorted(SCHEMA["properties"]["timing"]["required"])
    b = slipping("r1")
    assert sorted(b) == sorted(SLIPPING_SCHEMA["required"])


def test_example_prints_alerts_from_a_router(router):
    ex = subprocess.Popen([sys.executable, str(ROOT / "deploy/examples/alerts.py"), "--connect",
                           f"tcp/127.0.0.1:{router}", "--robot", "r1", "--count", "2"],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert ex.stdout.readline().startswith("listening on temu/v1/r1/alert/*")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{router}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as s:
        pub = s.declare_publisher("temu/v1/r1/alert/slip")
        deadline = time.time() + 20
        sent_bad = False
        while ex.poll() is None and time.time() < deadline:
            if not sent_bad:
                pub.put(b"not json")
                pub.put(json.dumps({**alert("r1"), "version": 2}).encode())
                sent_bad = True
            pub.put(json.dumps(alert("r1")).encode())
            s.put("temu/v1/r1/alert/slipping", json.dumps(slipping("r1")).encode())
            s.put("temu/v1/r1/alert/slipping", json.dumps(alert("r1")).encode())  # a slip alert on the wrong key: skipped
            s.put("temu/v1/r2/alert/slip", json.dumps(alert("r2")).encode())  # another robot: not subscribed
            time.sleep(0.2)
    out, err = ex.communicate(timeout=10)
    assert ex.returncode == 0, err
    assert "SLIP ALERT robot r1 episode 3 t=5.50 s p_slip 0.910" in out and "DEGRADED: tactile" in out, out
    assert "SLIPPING robot r1 episode 3 t=5.533 s p_slipping 0.970" in out, out
    assert "r2" not in out
