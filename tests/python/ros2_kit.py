"""What the ROS 2 tests share: real processes (`temu router`, services in client mode on loopback), an
eclipse-zenoh session, ROS 2 messages built and CDR-serialised by `rosbags` (not TEMU's code), a PNG
writer from the standard library, and archive reading with pyarrow."""

import json
import os
import signal
import socket
import struct
import subprocess
import time
import zlib
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import zenoh
from rosbags.typesys import Stores, get_typestore

ROOT = Path(__file__).resolve().parents[2]
TEMU = os.environ.get("TEMU_BIN", str(Path.home() / ".cache/temu/target/release/temu"))
TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
# Sensor stamps on a robot's Unix clock (a zero stamp is refused, and the simulator's clock starts at 0).
BASE_NS = 1_760_000_000_000_000_000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(cond, timeout: float, what: str, every: float = 0.02):
    deadline = time.time() + timeout
    while True:
        v = cond()
        if v:
            return v
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(every)


class Router:
    """A `temu router` on a free loopback port."""

    def __init__(self):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc = subprocess.Popen([TEMU, "router", "--listen", self.endpoint, "--no-multicast"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        def listening():
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                return True
            except OSError:
                assert self.proc.poll() is None, "router exited"
                return False
        wait_until(listening, 10, "the router to listen")

    def client_args(self) -> list:
        return ["--mode", "client", "--connect", self.endpoint, "--no-multicast"]

    def session(self) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(conf)

    def stop(self):
        self.proc.terminate()
        self.proc.wait(10)


class Service:
    """A `temu <args>` process; stdout/stderr kept for the assertions."""

    def __init__(self, args: list, log: Path):
        self.log = log
        self.err = open(log, "w")
        self.proc = subprocess.Popen([TEMU, *args], stdout=subprocess.PIPE, stderr=self.err, text=True)

    def stop(self, timeout: float = 30) -> str:
        """SIGINT (a clean stop), then its stdout; fails if it did not exit 0."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=timeout)
        self.err.close()
        assert self.proc.returncode == 0, f"exit {self.proc.returncode}\n{out}\n{self.log.read_text()}"
        return out

    def alive(self) -> bool:
        return self.proc.poll() is None


def await_matching(pub, what: str, timeout: float = 20):
    """Until `pub` has a matching subscriber (the service has subscribed): an event, not a sleep."""
    wait_until(lambda: pub.matching_status.matching, timeout, what)


def stamp(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(ns: int, frame: str = "base"):
    return T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame)


def cdr(msg, typename: str, little_endian: bool = True) -> bytes:
    return bytes(TS.serialize_cdr(msg, typename, little_endian=little_endian))


def image(ns: int, w: int, h: int, encoding: str, pixels: bytes, step: int | None = None):
    return T["sensor_msgs/msg/Image"](header=header(ns), height=h, width=w, encoding=encoding, is_bigendian=0,
                                      step=step if step is not None else len(pixels) // max(h, 1),
                                      data=np.frombuffer(pixels, dtype=np.uint8))


def compressed(ns: int, fmt: str, data: bytes):
    return T["sensor_msgs/msg/CompressedImage"](header=header(ns), format=fmt, data=np.frombuffer(data, dtype=np.uint8))


def wrench(ns: int, f, t):
    V = T["geometry_msgs/msg/Vector3"]
    return T["geometry_msgs/msg/WrenchStamped"](
        header=header(ns), wrench=T["geometry_msgs/msg/Wrench"](force=V(x=f[0], y=f[1], z=f[2]), torque=V(x=t[0], y=t[1], z=t[2])))


def joint_state(ns: int, names, position, velocity=(), effort=()):
    return T["sensor_msgs/msg/JointState"](header=header(ns), name=list(names),
                                           position=np.asarray(position, dtype=np.float64),
                                           velocity=np.asarray(velocity, dtype=np.float64),
                                           effort=np.asarray(effort, dtype=np.float64))


def float64(v: float):
    return T["std_msgs/msg/Float64"](data=v)


def png_rgb(w: int, h: int, rgb: bytes) -> bytes:
    """A truecolour PNG (zlib from the standard library), lossless."""
    raw = b"".join(b"\x00" + rgb[y * w * 3:(y + 1) * w * 3] for y in range(h))

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body) & 0xFFFFFFFF)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def toml_value(v) -> str:
    return json.dumps(v)  # strings, numbers and lists of strings are the same in TOML and JSON


def topic_map(header: dict, topics: list) -> str:
    """The `[ros2]` topic map TOML: `header` keys, then one `[[ros2.topics]]` per dict of `topics`."""
    out = ["[ros2]"] + [f"{k} = {toml_value(v)}" for k, v in header.items()]
    for t in topics:
        out += ["", "[[ros2.topics]]"] + [f"{k} = {toml_value(v)}" for k, v in t.items()]
    return "\n".join(out) + "\n"


def entry(topic: str, typename: str, stream: str, **fields) -> dict:
    return {"topic": topic, "type": typename, "stream": stream, **fields}


def rmw_key(domain: int, topic: str, typename: str) -> str:
    """rmw_zenoh's data key, with the type hash `rosbags` computes."""
    pkg, _, name = typename.split("/")
    return f"{domain}/{topic.strip('/')}/{pkg}::msg::dds_::{name}_/{TS.hash_rihs01(typename)}"


def read_stream(archive: Path, robot: str, stream: str) -> list:
    d = archive / f"robot={robot}" / f"stream={stream}"
    if not d.exists():
        return []
    rows = ds.dataset(d, format="parquet").to_table().to_pylist()
    return sorted(rows, key=lambda r: r["seq"])
