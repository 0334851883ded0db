"""A small robot network across hosts, under the secure profile: three Linux network namespaces joined by veth
pairs — a server (router, window, infer, metrics, recorder) and two robot hosts each running `temu ingest` for
its own robot with its own identity — all over mTLS (QUIC) with the fleet's access control.

1. Predictions for both robots arrive at a subscriber (an alert-consumer identity) on a robot host.
2. Robot r0's link goes through a relay that delays every datagram by 20 ms each way (the kernels here have no
   `tc netem`): every prediction of r0 is still delivered (no window is missing).
3. r0's link is cut for 10 s (`ip link set … down`) and restored: r0's predictions stop and then resume with no
   process restarted, while r1's never stop.

Needs root (namespaces); skipped with a message otherwise — never on CI (`CI=true`). Uses only addresses inside
the namespaces it makes, and removes them."""

import os
import queue
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from ros2_kit import ROOT, TEMU, wait_until

HOP_NS = 250_000_000
NET = "10.231"


def sh(*args, check=True):
    return subprocess.run(list(args), check=check, capture_output=True, text=True)


def can_make_namespaces() -> bool:
    if os.geteuid() != 0:
        return False
    name = f"temu-probe-{uuid.uuid4().hex[:6]}"
    ok = sh("ip", "netns", "add", name, check=False).returncode == 0
    if ok:
        sh("ip", "netns", "del", name, check=False)
    return ok


if not can_make_namespaces():
    if os.environ.get("CI") == "true":
        raise RuntimeError("CI must be able to make network namespaces (root, iproute2)")
    pytest.skip("network namespaces cannot be made here (needs root and iproute2)", allow_module_level=True)


class Lines:
    """A process's stdout lines, read on a thread (a test synchronises on what it prints)."""

    def __init__(self, proc):
        self.q, self.lines = queue.Queue(), []
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc):
        for line in proc.stdout:
            self.q.put(line.rstrip("\n"))

    def drain(self):
        while True:
            try:
                self.lines.append(self.q.get_nowait())
            except queue.Empty:
                return self.lines


@pytest.fixture()
def network():
    tag = uuid.uuid4().hex[:4]
    ns = {k: f"temu-{k}-{tag}" for k in ("server", "robot0", "robot1")}
    made, procs = [], []
    try:
        for n in ns.values():
            sh("ip", "netns", "add", n)
            made.append(n)
            sh("ip", "-n", n, "link", "set", "lo", "up")
        for i, robot in enumerate(("robot0", "robot1")):
            a, b = f"ts{tag}{i}", f"tr{tag}{i}"
            sh("ip", "link", "add", a, "type", "veth", "peer", "name", b)
            sh("ip", "link", "set", a, "netns", ns["server"])
            sh("ip", "link", "set", b, "netns", ns[robot])
            sh("ip", "-n", ns["server"], "addr", "add", f"{NET}.{i + 1}.1/24", "dev", a)
            sh("ip", "-n", ns[robot], "addr", "add", f"{NET}.{i + 1}.2/24", "dev", b)
            sh("ip", "-n", ns["server"], "link", "set", a, "up")
            sh("ip", "-n", ns[robot], "link", "set", b, "up")
        yield dict(ns=ns, procs=procs, link0=("robot0", f"tr{tag}0"))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(10)
        for n in made:
            sh("ip", "netns", "del", n, check=False)


def test_two_robot_hosts_through_a_delayed_and_cut_link(network, tmp_path):
    ns, procs = network["ns"], network["procs"]
    fleet = tmp_path / "fleet"
    sh(TEMU, "certs", "--out", str(fleet), "--robot", "r0", "--robot", "r1",
       "--router-host", f"{NET}.1.1", "--router-host", f"{NET}.2.1", "--router-host", "127.0.0.1")
    logs = tmp_path / "logs"
    logs.mkdir()

    def spawn(where, name, args, pipe=False):
        out = subprocess.PIPE if pipe else open(logs / f"{name}.log", "w")
        p = subprocess.Popen(["ip", "netns", "exec", ns[where], *args], stdout=out,
                             stderr=subprocess.STDOUT if not pipe else open(logs / f"{name}.err", "w"), text=True)
        procs.append(p)
        return p

    def identity(cn):
        return ["--tls-ca", str(fleet / "ca.pem"), "--tls-cert", str(fleet / cn / "cert.pem"), "--tls-key", str(fleet / cn / "key.pem")]

    def service(where, endpoint, cn, args):
        return [TEMU, *args, "--mode", "client", "--connect", endpoint, "--no-multicast", *identity(cn)]

    local = "quic/127.0.0.1:7447"
    spawn("server", "router", [TEMU, "router", "--listen", "quic/0.0.0.0:7447", "--no-multicast",
                               "--zenoh-config", str(fleet / "router.json5")])
    model = ROOT / "models/default/temu-default.onnx"
    spec = tmp_path / "spec.json"
    spec.write_text(sh(TEMU, "model", "spec", str(model)).stdout)
    spawn("server", "window", service("server", local, "temu-window", ["window", "--spec", str(spec)]))
    spawn("server", "infer", service("server", local, "temu-infer", ["infer", "--model", str(model)]))
    spawn("server", "metrics", service("server", local, "temu-metrics", ["metrics", "--no-rerun", "--prometheus", "127.0.0.1:0"]))
    spawn("server", "record", service("server", local, "temu-recorder", ["record", "--out", str(tmp_path / "archive")]))
    # r0's host dials the relay (20 ms each way) in front of the router; r1's host dials the router directly.
    relay = spawn("server", "relay", [sys.executable, str(Path(__file__).with_name("netns_tools.py")), "relay",
                                      f"{NET}.1.1", "7448", "127.0.0.1", "7447", "0.020"], pipe=True)
    assert relay.stdout.readline().strip() == "relaying"
    sub = spawn("robot1", "subscriber", [sys.executable, str(Path(__file__).with_name("netns_tools.py")), "subscribe",
                                         f"quic/{NET}.2.1:7447", str(fleet / "ca.pem"), str(fleet / "temu-alerts/cert.pem"),
                                         str(fleet / "temu-alerts/key.pem")], pipe=True)
    lines = Lines(sub)
    wait_until(lambda: "subscribed" in lines.drain(), 30, "the subscriber on robot1's host to connect")
    for i, (host, endpoint) in enumerate([("robot0", f"quic/{NET}.1.1:7448"), ("robot1", f"quic/{NET}.2.1:7447")]):
        spawn(host, f"ingest{i}", service(host, endpoint, f"temu-ingest-r{i}",
                                          ["ingest", "--robots", "1", "--first-robot", str(i), "--seed", "5", "--rate", "2"]))

    def preds(robot):
        return [int(x.split()[2]) for x in lines.drain() if x.startswith(f"prediction {robot} ")]

    def alive():
        for p in procs:
            assert p.poll() is None, f"{p.args} exited; logs in {logs}: " + "".join(
                f.read_text()[-2000:] for f in logs.glob("*.log"))
        return True

    # 1. Both robots' predictions arrive on robot1's host.
    wait_until(lambda: alive() and len(preds("r0")) >= 24 and len(preds("r1")) >= 24, 90, "predictions of both robots")
    # 2. Through the 20 ms relay, r0 loses no window: its first 24 window ends (3 s of sensor time, inside the
    #    first episode) are consecutive hops.
    ends = preds("r0")[:24]
    assert all(b - a == HOP_NS for a, b in zip(ends, ends[1:])), ends
    # 3. Cut r0's link for 10 s, then restore it.
    where, dev = network["link0"]
    before = len(preds("r0"))
    sh("ip", "-n", ns[where], "link", "set", dev, "down")
    cut_at = time.time()
    time.sleep(1.0)  # what was in flight when the link went down
    during_start = len(preds("r0"))
    r1_during_start = len(preds("r1"))
    time.sleep(9.0)  # the cut lasts 10 s: a duration under test, not a synchronisation
    during = len(preds("r0")) - during_start
    r1_during = len(preds("r1")) - r1_during_start
    sh("ip", "-n", ns[where], "link", "set", dev, "up")
    assert during == 0, f"{during} predictions of r0 arrived while its link was down"
    assert r1_during >= 20, f"r1 kept going during r0's cut: {r1_during} predictions in 9 s"
    after = len(preds("r0"))
    wait_until(lambda: alive() and len(preds("r0")) >= after + 12, 90, "r0's predictions to resume after the cut")
    assert before > 0 and time.time() - cut_at >= 10
