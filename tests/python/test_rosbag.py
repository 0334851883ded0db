"""rosbag2 bags written by `rosbags` (MCAP and sqlite3) → `temu import rosbag` → an archive equal to the
one the bag was made from; then that archive through windowing and inference, with the slip alerts also
published to ROS 2 in the rmw_zenoh layout and decoded by `rosbags` as `std_msgs/msg/String`.

The bag is made from a simulated archive (`temu sim`): every message becomes its ROS 2 counterpart — the
GelSight frame a raw rgb8 `Image`, the main camera a JPEG `CompressedImage` (the frames of the same simulation
stored as JPEG, `temu sim --jpeg-quality 90`: they must come back as the same bytes, passed through undecoded),
the side camera bgr8, the top
camera rgba8 with padded rows, F/T a `WrenchStamped`, the arm a `JointState` in another joint order with
an extra joint, the gripper a `JointState` (finger position = width, effort = force) plus the grasp-force
command on a `Float64` stamped by receive time — and must come back exactly."""

import json
import struct
import subprocess

import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from ros2_kit import (BASE_NS, ROOT, TEMU, TS, Router, Service, await_matching, cdr, compressed, entry, float64, image, joint_state, topic_map,
                      read_stream, rmw_key, wait_until, wrench)

ARM = ["j1", "j2", "j3", "j4", "j5", "j6"]
BAG_ORDER = ["j6", "j2", "tool_changer", "j1", "j5", "j3", "j4"]

MAP = topic_map({"robot": "arm1"}, [
    entry("/gelsight/image_raw", "sensor_msgs/msg/Image", "tactile"),
    entry("/camera/main/compressed", "sensor_msgs/msg/CompressedImage", "rgb"),
    entry("/camera/side/image_raw", "sensor_msgs/msg/Image", "side_cam"),
    entry("/camera/top/image_raw", "sensor_msgs/msg/Image", "top_cam"),
    entry("/wrist/ft", "geometry_msgs/msg/WrenchStamped", "ft"),
    entry("/arm/joint_states", "sensor_msgs/msg/JointState", "joints", joints=ARM),
    entry("/gripper/joint_states", "sensor_msgs/msg/JointState", "gripper", width_joint="finger", force_joint="finger"),
    entry("/gripper/force_command", "std_msgs/msg/Float64", "gripper", field="command", stamp="receive"),
])

STREAMS = ["tactile", "rgb", "side_cam", "top_cam", "ft", "joints", "gripper"]


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "archive"
    subprocess.run([TEMU, "sim", "--episodes", "2", "--robots", "1", "--seed", "11", "--out", str(out)], check=True)
    # The same simulation with its frames stored as JPEG: the main camera's source.
    subprocess.run([TEMU, "sim", "--episodes", "2", "--robots", "1", "--seed", "11", "--jpeg-quality", "90",
                    "--out", str(out.parent / "jpeg")], check=True)
    return out


def source(sim, s):
    """The archive a stream of the bag is made from: the main camera's JPEG frames, the rest raw."""
    return sim.parent / "jpeg" if s == "rgb" else sim


def bag_messages(sim):
    """(receive ns, topic, type, CDR bytes) for every message of the simulated robot, in time order."""
    out = []
    for s in STREAMS:
        for r in read_stream(source(sim, s), "r0", s):
            t = BASE_NS + r["stamp_ns"]
            if s in ("tactile", "rgb", "side_cam", "top_cam"):
                w, h, px = r["width"], r["height"], r["data"]
                if s == "tactile":
                    out.append((t, 0, "/gelsight/image_raw", "sensor_msgs/msg/Image", image(t, w, h, "rgb8", px)))
                elif s == "rgb":
                    assert r["encoding"] == "jpeg"
                    out.append((t, 0, "/camera/main/compressed", "sensor_msgs/msg/CompressedImage", compressed(t, "jpeg", px)))
                elif s == "side_cam":
                    bgr = b"".join(px[i:i + 3][::-1] for i in range(0, len(px), 3))
                    out.append((t, 0, "/camera/side/image_raw", "sensor_msgs/msg/Image", image(t, w, h, "bgr8", bgr)))
                else:
                    rows = [b"".join(px[y * w * 3 + i:y * w * 3 + i + 3] + b"\xff" for i in range(0, w * 3, 3)) + b"\0" * 4 for y in range(h)]
                    out.append((t, 0, "/camera/top/image_raw", "sensor_msgs/msg/Image", image(t, w, h, "rgba8", b"".join(rows), step=w * 4 + 4)))
            elif s == "ft":
                out.append((t, 0, "/wrist/ft", "geometry_msgs/msg/WrenchStamped",
                            wrench(t, (r["fx"], r["fy"], r["fz"]), (r["tx"], r["ty"], r["tz"]))))
            elif s == "joints":
                pos, vel = dict(zip(ARM, r["position"])), dict(zip(ARM, r["velocity"]))
                out.append((t, 0, "/arm/joint_states", "sensor_msgs/msg/JointState",
                            joint_state(t, BAG_ORDER, [pos.get(n, 0.3) for n in BAG_ORDER], [vel.get(n, 0.0) for n in BAG_ORDER], [])))
            else:
                # The command first (same receive time), so the gripper JointState completes the message with it.
                out.append((t, 0, "/gripper/force_command", "std_msgs/msg/Float64", float64(r["command_force_n"])))
                out.append((t, 1, "/gripper/joint_states", "sensor_msgs/msg/JointState",
                            joint_state(t, ["finger"], [r["width_m"]], [0.0], [r["force_n"]])))
    out.sort(key=lambda m: (m[0], m[1]))
    return out


def write_bag(path, sim, plugin):
    conns = {}
    n = 0
    with Writer(path, version=9, storage_plugin=plugin) as w:
        for t, _, topic, ty, msg in bag_messages(sim):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, ty, typestore=TS)
            w.write(conns[topic], t, cdr(msg, ty))
            n += 1
        # A topic the map does not name: reported, not imported.
        diag = w.add_connection("/diagnostics_text", "std_msgs/msg/String", typestore=TS)
        for k in range(3):
            w.write(diag, BASE_NS + k, cdr(TS.types["std_msgs/msg/String"](data=f"ok {k}"), "std_msgs/msg/String"))
    return n


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def imported(request, sim, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(f"bag-{request.param}")
    bag = tmp / "bag"
    plugin = StoragePlugin.MCAP if request.param == "mcap" else StoragePlugin.SQLITE3
    n = write_bag(bag, sim, plugin)
    (tmp / "map.toml").write_text(MAP)
    out = tmp / "archive"
    p = subprocess.run([TEMU, "import", "rosbag", "--src", str(bag), "--out", str(out), "--map", str(tmp / "map.toml")],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return dict(archive=out, bag=bag, messages=n, stdout=p.stdout, tmp=tmp)


def test_the_bag_comes_back_as_the_archive_it_was_made_from(sim, imported):
    out = imported["archive"]
    for s in STREAMS:
        want, got = read_stream(source(sim, s), "r0", s), read_stream(out, "arm1", s)
        assert len(got) == len(want) > 0, s
        for a, b in zip(want, got):
            b = dict(b)
            assert b.pop("stamp_ns") == BASE_NS + a["stamp_ns"], s
            assert b == {k: v for k, v in a.items() if k != "stamp_ns"}, s


def test_the_import_report_names_every_topic(imported, sim):
    rep = json.loads((imported["archive"] / "rosbag_import_report.json").read_text())
    assert rep["messages_read"] == imported["messages"] + 3
    counts = {s: len(read_stream(sim, "r0", s)) for s in STREAMS}
    topics = rep["topics"]
    assert topics["/wrist/ft"]["emitted"] == topics["/wrist/ft"]["received"] == counts["ft"]
    assert topics["/gripper/joint_states"]["emitted"] == counts["gripper"]
    assert topics["/gripper/force_command"]["held"] == counts["gripper"]
    assert all(not t["dropped"] for t in topics.values()), topics
    assert rep["unmapped"]["/diagnostics_text"]["messages"] == 3
    assert "/diagnostics_text (std_msgs/msg/String): 3 messages not imported" in imported["stdout"]


def test_a_bad_map_is_refused_naming_the_key(tmp_path, imported):
    (tmp_path / "map.toml").write_text(MAP.replace('stream = "ft"', 'stream = "fft"'))
    p = subprocess.run([TEMU, "import", "rosbag", "--src", str(imported["bag"]), "--out", str(tmp_path / "a"),
                        "--map", str(tmp_path / "map.toml")], capture_output=True, text=True)
    assert p.returncode != 0 and "ros2.topics[4].stream" in p.stderr, p.stderr


def test_windows_predictions_and_alerts_back_to_ros2(imported, tmp_path):
    """The imported archive, replayed → temu window → temu infer, which also publishes every slip alert as
    a std_msgs/String on the rmw_zenoh key of /temu/slip_alert, with rmw_zenoh's attachment."""
    if imported["tmp"].name.startswith("bag-sqlite3"):
        pytest.skip("one storage format through the pipeline is enough")
    spec = tmp_path / "spec.json"
    model = str(ROOT / "models/default/temu-default.onnx")
    spec.write_text(subprocess.run([TEMU, "model", "spec", model], check=True, capture_output=True, text=True).stdout)
    infer_cfg = tmp_path / "infer.toml"
    # A low threshold: this test is about the ROS 2 path of every alert, not about the model's judgement. A robot
    # from ROS 2 publishes no episode events: the `[alert_without_events]` block is its policy.
    infer_cfg.write_text(f"model = \"{model}\"\n\n[alert_without_events]\nthreshold = 0.02\nconsecutive = 1\nhysteresis = 0.0\ncooldown_ms = 0\n\n"
                         "[ros2_alerts]\nenabled = true\ntopic = \"/temu/slip_alert\"\nlayout = \"rmw_zenoh\"\ndomain_id = 0\n")
    router = Router()
    try:
        with router.session() as z:
            win = Service(["window", "--spec", str(spec), *router.client_args()], tmp_path / "window.log")
            inf = Service(["infer", "--config", str(infer_cfg), *router.client_args()], tmp_path / "infer.log")
            preds, alerts, ros = [], [], []
            z.declare_subscriber("temu/v1/arm1/prediction", lambda s: preds.append(json.loads(bytes(s.payload.to_bytes()))))
            z.declare_subscriber("temu/v1/arm1/alert/slip", lambda s: alerts.append(json.loads(bytes(s.payload.to_bytes()))))
            key = rmw_key(0, "/temu/slip_alert", "std_msgs/msg/String")
            z.declare_subscriber(key, lambda s: ros.append((bytes(s.payload.to_bytes()), bytes(s.attachment.to_bytes()) if s.attachment else None)))
            await_matching(z.declare_publisher("temu/v1/arm1/sensor/ft"), "the windowing service to subscribe")
            await_matching(z.declare_publisher("temu/v1/arm1/window"), "the inference service to subscribe")
            rep = subprocess.run([TEMU, "replay", str(imported["archive"]), "--rate", "8", *router.client_args()],
                                 capture_output=True, text=True, timeout=120)
            assert rep.returncode == 0, rep.stderr
            wait_until(lambda: preds and ros, 60, "predictions and ROS 2 alerts")
            inf.stop()
            win.stop()
            wait_until(lambda: len(ros) == len(alerts), 10, "every alert on both keys")
    finally:
        router.stop()
    assert all(p["robot"] == "arm1" for p in preds)
    assert len(ros) == len(alerts) > 0
    for i, ((payload, att), alert) in enumerate(zip(ros, alerts), start=1):
        assert payload[:4] == b"\x00\x01\x00\x00", "little-endian CDR"
        msg = TS.deserialize_cdr(payload, "std_msgs/msg/String")
        assert json.loads(msg.data) == alert
        # rmw_zenoh (>= 0.2.4): i64 LE sequence number from 1, i64 LE source time (Unix ns), 0x10, 16-byte GID.
        assert att is not None and len(att) == 33 and att[16] == 0x10
        seq, ts = struct.unpack("<qq", att[:16])
        assert seq == i and abs(ts - alert["published_unix_ns"]) < 5_000_000_000
    assert len({att[17:] for _, att in ros}) == 1, "one publisher GID"
