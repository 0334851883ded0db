"""TEMU slip alerts in Python robot code, with eclipse-zenoh (`pip install eclipse-zenoh==1.10.2`).

    python deploy/examples/alerts.py                                   # peer mode, multicast scouting
    python deploy/examples/alerts.py --connect tcp/ROUTER:7447 --robot r3
    python deploy/examples/alerts.py --kind slipping                   # the slip-onset model's alerts only

Two kinds of alert, each JSON on its own key:
- `temu/v1/<robot>/alert/slip`: the predictive model foresees a slip during the shake
  (schemas/json/slip_alert.schema.json);
- `temu/v1/<robot>/alert/slipping`: the slip-onset model sees the object slipping now, at a tactile
  frame (schemas/json/slipping_alert.schema.json) — the one to re-grip on.
Replace `on_alert` / `on_slipping` with what the robot should do (re-grip, slow the motion, stop).
"""

import argparse
import json
import sys

import zenoh

FORMAT = "temu-slip-alert"
SLIPPING_FORMAT = "temu-slipping-alert"
NEWEST_VERSION = 1


def on_alert(alert: dict) -> None:
    degraded = f"  DEGRADED: {','.join(alert['degraded'])}" if alert["degraded"] else ""
    latency = "?" if alert["latency_ms"] is None else f"{alert['latency_ms']:.1f} ms"
    print(f"SLIP ALERT robot {alert['robot']} episode {alert['episode']} t={alert['window_end_ns'] / 1e9:.2f} s "
          f"p_slip {alert['p_slip']:.3f} (>= {alert['threshold']:.2f} x {alert['consecutive']}) latency {latency}"
          f"{degraded}", flush=True)


def on_slipping(alert: dict) -> None:
    latency = "?" if alert["latency_ms"] is None else f"{alert['latency_ms']:.1f} ms"
    print(f"SLIPPING robot {alert['robot']} episode {alert['episode']} t={alert['frame_stamp_ns'] / 1e9:.3f} s "
          f"p_slipping {alert['p_slipping']:.3f} (>= {alert['threshold']:.2f}) latency {latency}", flush=True)


def config(connect: str | None) -> zenoh.Config:
    conf = zenoh.Config()
    if connect:
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", help="a router endpoint, e.g. tcp/192.168.1.10:7447 (default: peer mode)")
    ap.add_argument("--robot", default="*", help="robot id (default: every robot)")
    ap.add_argument("--count", type=int, default=0, help="exit after this many alerts (default: run until Ctrl-C)")
    ap.add_argument("--kind", choices=["both", "slip", "slipping"], default="both",
                    help="which alerts: the predictive model's (slip), the slip-onset model's (slipping), or both")
    a = ap.parse_args(argv)
    # `*` is one key chunk: `alert/*` is exactly alert/slip and alert/slipping.
    key = f"temu/v1/{a.robot}/alert/" + ("*" if a.kind == "both" else a.kind)
    handlers = {"slip": (FORMAT, on_alert), "slipping": (SLIPPING_FORMAT, on_slipping)}
    seen = 0
    with zenoh.open(config(a.connect)) as session:
        with session.declare_subscriber(key) as sub:
            print(f"listening on {key}", flush=True)
            for sample in sub:
                kind = str(sample.key_expr).rsplit("/", 1)[-1]
                if kind not in handlers:
                    continue  # a newer kind of alert this example does not know
                fmt, handle = handlers[kind]
                try:
                    alert = json.loads(sample.payload.to_bytes())
                except ValueError as e:
                    print(f"{sample.key_expr}: not JSON ({e}), skipped", file=sys.stderr)
                    continue
                if alert.get("format") != fmt or alert.get("version", NEWEST_VERSION + 1) > NEWEST_VERSION:
                    print(f"{sample.key_expr}: not a version-{NEWEST_VERSION} {fmt}, skipped", file=sys.stderr)
                    continue
                handle(alert)
                seen += 1
                if a.count and seen >= a.count:
                    break
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:
        raise SystemExit(0)
