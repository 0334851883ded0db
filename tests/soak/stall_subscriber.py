"""Stall one `temu demo` service (SIGSTOP) for a while and log which Zenoh
shared-memory segments (/dev/shm/<id>.zenoh) each service maps, and when
(RELIABILITY.md, "The soak's one-time step, attributed").

usage: python3 tests/soak/stall_subscriber.py OUTDIR DURATION STOP_AT STOP_FOR VICTIM [more demo flags]
e.g.   python3 tests/soak/stall_subscriber.py out/stall 120 50 8 metrics
writes OUTDIR/events.txt (first sighting of each segment per process, the SIGSTOP/SIGCONT
moments), OUTDIR/demo.out and OUTDIR/rss.csv (+ .shm.csv). TEMU= the binary (default: the
Makefile's target directory)."""
import os, signal, subprocess, sys, time
out, dur, stop_at, stop_for, victim = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
extra = sys.argv[6:]
temu = os.environ.get("TEMU", os.path.expanduser("~/.cache/temu/target/release/temu"))
os.makedirs(out, exist_ok=True)
cmd = [temu, "demo", "--robots", "8", "--rate", "4", "--duration", str(dur), "--no-onset", "--qos", "lossless",
       "--out", out + "/demo", "--rss-log", out + "/rss.csv"] + extra
log = open(out + "/demo.out", "w")
demo = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
def children():
    kids = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit(): continue
        try:
            st = open(f"/proc/{pid}/stat").read()
            ppid = int(st.rsplit(")", 1)[1].split()[1])
            if ppid == demo.pid:
                args = open(f"/proc/{pid}/cmdline").read().split("\0")
                kids[args[1] if len(args) > 1 else "?"] = int(pid)
        except Exception: pass
    return kids
def segs(pid):
    s = {}
    try:
        for line in open(f"/proc/{pid}/maps"):
            if "/dev/shm/" in line and ".zenoh" in line:
                a, b = line.split()[0].split("-")
                name = line.split("/dev/shm/")[1].split(".zenoh")[0]
                s[name] = s.get(name, 0) + (int(b, 16) - int(a, 16)) / 1048576
    except Exception: pass
    return s
t0 = time.time(); seen = {}; stopped = None
ev = open(out + "/events.txt", "w")
while demo.poll() is None:
    t = time.time() - t0
    kids = children()
    for name, pid in kids.items():
        for seg, mb in segs(pid).items():
            if (name, seg) not in seen:
                seen[(name, seg)] = t
                print(f"{t:6.1f} {name:8s} maps {seg} {mb:.1f} MB", file=ev, flush=True)
    if stopped is None and t >= stop_at and victim in kids:
        os.kill(kids[victim], signal.SIGSTOP); stopped = t
        print(f"{t:6.1f} SIGSTOP {victim}", file=ev, flush=True)
    if stopped is not None and stopped > 0 and t >= stopped + stop_for:
        os.kill(kids[victim], signal.SIGCONT); stopped = -1
        print(f"{t:6.1f} SIGCONT {victim}", file=ev, flush=True)
    time.sleep(0.5)
print("demo rc", demo.returncode, file=ev, flush=True)
