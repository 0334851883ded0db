#!/usr/bin/env python3
"""Watch the TCP links of a running `temu router` on this host, to tell a stalled link from a slow service.

    python3 deploy/tools/router_links.py sample --out links.jsonl [--period 0.1] [--pid PID]
    python3 deploy/tools/router_links.py stalls links.jsonl [--min-bytes 500000]

`sample` finds the router (`temu router --listen tcp/…`, or --pid), then every PERIOD seconds writes one JSON
line: the time, the state and kernel wait channel of each router thread (Zenoh's `rx-*` threads read the
links), and `ss -tnpiom` for every TCP connection to its port, both ends, named by the process at the other
end (`temu window`, `temu infer`, … with `-onset` where its arguments say so). It stops when the router exits.

`stalls` prints, for each client, the spans where bytes it wrote piled up unsent (`notsent`) while the
router's end held nothing unread: the router was ready to read and the client's kernel did not send — with
the window the client saw, the loopback MSS, and the persist timer (the sender probing a window it thinks is
too small). A span where the router's end is full instead is the router (or a service behind it) being slow.
Needs `ss` (iproute2); Linux only.
"""
import argparse
import json
import os
import re
import subprocess
import sys
import time


def find_router(pid=None):
    pids = [str(pid)] if pid else [p for p in os.listdir("/proc") if p.isdigit()]
    for p in pids:
        try:
            cmd = open(f"/proc/{p}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if len(cmd) > 1 and cmd[0].endswith(b"temu") and cmd[1] == b"router":
            for a in cmd:
                m = re.match(rb"tcp/[^ ]*:(\d+)$", a)
                if m:
                    return int(p), int(m.group(1))
    return None


def process_name(pid, cache={}):
    if pid not in cache:
        try:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
            name = cmd[1].decode() if len(cmd) > 1 and cmd[0].endswith(b"temu") else os.path.basename(cmd[0].decode())
            if any(b"onset" in c for c in cmd[2:]):
                name += "-onset"
        except (OSError, IndexError):
            name = "?"
        cache[pid] = name
    return cache[pid]


def parse_ss(text, port):
    """One dict per connection end: owner, local/peer address, Recv-Q, Send-Q and the `-i -m -o` fields."""
    ends, lines = [], text.splitlines()
    for head, info in zip(lines[0::2], lines[1::2]):
        f = head.split()
        if len(f) < 4:
            continue
        pid = re.search(r"pid=(\d+)", head)
        e = {"owner": process_name(int(pid.group(1))) if pid else "?", "local": f[2], "peer": f[3],
             "recv_q": int(f[0]), "send_q": int(f[1]), "router_side": f[2].endswith(f":{port}")}
        timer = re.search(r"timer:\((\w+),([\d.]+m?s)", head)
        if timer:
            e["timer"] = timer.group(1)
        for k in ("snd_wnd", "notsent", "mss", "rcv_ssthresh", "rcv_space"):
            m = re.search(rf"\b{k}:(\d+)", info)
            e[k] = int(m.group(1)) if m else 0
        m = re.search(r"skmem:\(r(\d+),rb(\d+)", info)
        if m:
            e["rmem"], e["rcvbuf"] = int(m.group(1)), int(m.group(2))
        ends.append(e)
    return ends


def sample(args):
    found = None
    while found is None:
        found = find_router(args.pid)
        if found is None:
            time.sleep(0.05)
    pid, port = found
    print(f"router pid {pid}, port {port} → {args.out}", file=sys.stderr)
    with open(args.out, "w") as out:
        while os.path.exists(f"/proc/{pid}"):
            t = time.time()
            threads = []
            for tid in os.listdir(f"/proc/{pid}/task"):
                try:
                    comm = open(f"/proc/{pid}/task/{tid}/comm").read().strip()
                    state = open(f"/proc/{pid}/task/{tid}/stat").read().rsplit(")", 1)[1].split()[0]
                    wchan = open(f"/proc/{pid}/task/{tid}/wchan").read().strip()
                    threads.append([comm, state, wchan])
                except OSError:
                    pass
            ss = subprocess.run(["ss", "-tnpiomH", "state", "established", f"( sport = :{port} or dport = :{port} )"],
                                capture_output=True, text=True).stdout
            out.write(json.dumps({"t": t, "threads": threads, "links": parse_ss(ss, port)}) + "\n")
            time.sleep(max(0.0, args.period - (time.time() - t)))


def stalls(args):
    rows = [json.loads(l) for l in open(args.file)]
    if not rows:
        sys.exit("no samples")
    t0, spans = rows[0]["t"], {}
    for r in rows:
        ends = r["links"]
        router_end = {e["peer"]: e for e in ends if e["router_side"]}
        for e in ends:
            if e["router_side"]:
                continue
            peer_end = router_end.get(e["local"], {})
            key = (e["owner"], e["local"])
            stuck = e.get("notsent", 0) > 0 and peer_end.get("recv_q", 1) == 0
            span = spans.setdefault(key, {"open": None, "done": []})
            if stuck and span["open"] is None:
                span["open"] = {"from": r["t"] - t0, "max_notsent": 0, "snd_wnd": set(), "mss": e["mss"], "timers": set(),
                                "router_rcvbuf": peer_end.get("rcvbuf"), "router_rcv_ssthresh": peer_end.get("rcv_ssthresh")}
            if stuck:
                o = span["open"]
                o["to"] = r["t"] - t0
                o["max_notsent"] = max(o["max_notsent"], e["notsent"])
                o["snd_wnd"].add(e["snd_wnd"])
                o["timers"].add(e.get("timer", "-"))
            elif span["open"] is not None:
                span["done"].append(span["open"])
                span["open"] = None
    for (owner, local), span in sorted(spans.items()):
        for s in span["done"] + ([span["open"]] if span["open"] else []):
            if s["max_notsent"] < args.min_bytes:
                continue
            print(f"{owner} ({local}): {s['from']:.1f}–{s['to']:.1f} s: up to {s['max_notsent']:,} B unsent, router end empty; "
                  f"window seen {sorted(s['snd_wnd'])}, mss {s['mss']}, timers {sorted(s['timers'])}, "
                  f"router rcvbuf {s['router_rcvbuf']}, rcv_ssthresh {s['router_rcv_ssthresh']}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sample")
    s.add_argument("--out", required=True)
    s.add_argument("--period", type=float, default=0.1)
    s.add_argument("--pid", type=int)
    a = sub.add_parser("stalls")
    a.add_argument("file")
    a.add_argument("--min-bytes", type=int, default=500_000)
    args = ap.parse_args()
    sample(args) if args.cmd == "sample" else stalls(args)


if __name__ == "__main__":
    main()
