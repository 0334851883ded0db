"""ROS 2 topics live over Zenoh → `temu ingest --source ros2` → `temu record`, in both key layouts.

The samples are ROS 2 messages serialised to CDR by `rosbags` and published with eclipse-zenoh on the keys
zenoh-bridge-ros2dds (a fleet under a bridge namespace) and rmw_zenoh (one robot, a domain id, the types'
RIHS01 hashes) would use. Every value, stamp and order is checked in the recorded archive, and every bad
input is counted per topic and reason while the service keeps publishing what follows it."""

import re
import struct

import pytest

from ros2_kit import (BASE_NS, Router, Service, await_matching, cdr, compressed, entry, float64, image, topic_map,
                      joint_state, png_rgb, read_stream, rmw_key, wait_until, wrench)

ARM = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]

IMG = "sensor_msgs/msg/Image"
CIMG = "sensor_msgs/msg/CompressedImage"
WR = "geometry_msgs/msg/WrenchStamped"
JS = "sensor_msgs/msg/JointState"
F64 = "std_msgs/msg/Float64"

TOPICS = [
    entry("/gelsight/image_raw", IMG, "tactile"),
    entry("/camera/main/compressed", CIMG, "rgb"),
    entry("/wrist/ft", WR, "ft"),
    entry("/joint_states", JS, "joints", joints=ARM),
    entry("/joint_states", JS, "gripper", width_joint="finger_joint", force_joint="finger_joint"),  # one topic, two streams
    entry("/gripper/force_command", F64, "gripper", field="command", stamp="receive"),
]

LAYOUTS = {
    # zenoh-bridge-ros2dds with namespace "lab"; two robots, each under /<robot>/.
    "bridge": dict(header={"layout": "bridge", "robots": ["arm1", "arm2"], "bridge_namespace": "lab"}, fleet=["arm1", "arm2"],
                   key=lambda robot, topic, ty: f"lab/{robot}{topic}".lstrip("/")),
    # rmw_zenoh on domain 7; one robot named in the map.
    "rmw_zenoh": dict(header={"layout": "rmw_zenoh", "robot": "arm1", "domain_id": 7}, fleet=["arm1"],
                      key=lambda robot, topic, ty: rmw_key(7, topic, ty)),
}



def ms(k: float) -> int:
    return BASE_NS + int(k * 1_000_000)


@pytest.mark.parametrize("layout", ["bridge", "rmw_zenoh"])
def test_live_topics_to_archive(layout, tmp_path):
    L = LAYOUTS[layout]
    cfg = tmp_path / "ingest.toml"
    cfg.write_text(topic_map(L["header"], TOPICS))
    router = Router()
    try:
        with router.session() as z:
            rec = Service(["record", "--out", str(tmp_path / "archive"), *router.client_args()], tmp_path / "record.log")
            ing = Service(["ingest", "--source", "ros2", "--config", str(cfg), *router.client_args()], tmp_path / "ingest.log")
            # What ingest publishes, as it publishes it (the sync point; the archive is checked after).
            seen, commands = [], {r: [] for r in L["fleet"]}

            def on_sample(s):
                key = str(s.key_expr)
                seen.append(key)
                robot, stream = key.split("/")[2], key.split("/")[-1]
                if stream == "gripper":  # TEMU wire format (schemas/src/wire.rs): command_force_n is the last f32
                    commands[robot].append(struct.unpack("<f", bytes(s.payload.to_bytes())[-4:])[0])
            sub = z.declare_subscriber("temu/v1/*/sensor/*", on_sample)
            for robot in L["fleet"]:
                await_matching(z.declare_publisher(f"temu/v1/{robot}/sensor/ft"), "the recorder to subscribe")
            pubs = {}

            def pub(robot, topic, ty):
                k = (robot, topic)
                if k not in pubs:
                    pubs[k] = z.declare_publisher(L["key"](robot, topic, ty))
                    await_matching(pubs[k], f"ingest to subscribe to {topic}")
                return pubs[k]

            expected = {}
            for n, robot in enumerate(L["fleet"]):
                off = 100.0 * n  # each robot its own values
                ft = pub(robot, "/wrist/ft", WR)
                good_ft = []
                for k in range(5):
                    f, t = (1.0 + k + off, -2.0, 3.5), (0.25, 0.5 * k, -0.125)
                    ft.put(cdr(wrench(ms(10 * k), f, t), WR, little_endian=(k != 2)))  # one big-endian sample
                    good_ft.append((ms(10 * k), f, t))
                # Bad input: not valid CDR for the type, truncated, zero stamp, a stamp behind the last one.
                ft.put(b"\x00\x01\x00\x00\x01\x02\x03")
                ft.put(b"\x00\x01")
                ft.put(cdr(wrench(0, (9, 9, 9), (9, 9, 9)), WR))
                ft.put(cdr(wrench(ms(15), (9, 9, 9), (9, 9, 9)), WR))
                for k in range(5, 7):
                    f, t = (1.0 + k + off, -2.0, 3.5), (0.25, 0.5 * k, -0.125)
                    ft.put(cdr(wrench(ms(10 * k), f, t), WR))
                    good_ft.append((ms(10 * k), f, t))

                tac = pub(robot, "/gelsight/image_raw", IMG)
                px = bytes(range(12))
                # rgb8 2x2 with a padded step (8 bytes per row), bgr8 2x2, an unsupported encoding, mono8 3x2.
                padded = px[0:6] + b"\xee\xee" + px[6:12] + b"\xee\xee"
                tac.put(cdr(image(ms(0), 2, 2, "rgb8", padded, step=8), IMG))
                tac.put(cdr(image(ms(33), 2, 2, "bgr8", px), IMG))
                tac.put(cdr(image(ms(50), 2, 2, "16UC1", bytes(8)), IMG))
                tac.put(cdr(image(ms(66), 3, 2, "mono8", bytes([7, 8, 9, 10, 11, 12])), IMG))
                bgr_as_rgb = b"".join(px[i:i + 3][::-1] for i in range(0, 12, 3))

                cam = pub(robot, "/camera/main/compressed", CIMG)
                rgb = bytes((x * 37 + off_i) % 256 for off_i, x in enumerate(range(4 * 3 * 3)))
                cam.put(cdr(compressed(ms(0), "png", png_rgb(4, 3, rgb)), CIMG))
                cam.put(cdr(compressed(ms(200), "jpeg", b"\xff\xd8\xff not really a jpeg"), CIMG))

                js = pub(robot, "/joint_states", JS)
                order = [ARM[i] for i in (3, 0, 5, 1, 4, 2)] + ["finger_joint", "head_pan"]
                good_js = []
                for k in range(2):
                    pos = {nm: 0.1 * i + k + off for i, nm in enumerate(ARM)}
                    vel = {nm: -0.01 * i - k for i, nm in enumerate(ARM)}
                    js.put(cdr(joint_state(ms(8 * k), order, [pos.get(nm, 0.04 - 0.01 * k) for nm in order],
                                           [vel.get(nm, 0.0) for nm in order], [0.0] * 6 + [3.0 + k, 0.0]), JS))
                    good_js.append((ms(8 * k), [pos[nm] for nm in ARM], [vel[nm] for nm in ARM], 0.04 - 0.01 * k, 3.0 + k))
                # Without the named joints: refused for both streams. With an empty velocity: zero velocities.
                js.put(cdr(joint_state(ms(20), ["a", "b"], [1.0, 2.0], [], []), JS))
                pos = {nm: 2.0 + i for i, nm in enumerate(ARM)}
                js.put(cdr(joint_state(ms(24), order, [pos.get(nm, 0.02) for nm in order], [], [0.0] * 6 + [5.0, 0.0]), JS))
                good_js.append((ms(24), [pos[nm] for nm in ARM], [0.0] * 6, 0.02, 5.0))
                # The grasp-force command arrives on its own topic; the next JointState completes the gripper
                # message with it. Sent until a gripper message carrying it comes back (another subscription).
                pub(robot, "/gripper/force_command", F64).put(cdr(float64(12.5), F64))

                def command_seen():
                    assert ing.alive(), ing.log.read_text()
                    t = ms(25 + len(good_js))
                    js.put(cdr(joint_state(t, order, [0.5] * 6 + [0.01, 0.0], [0.0] * 8, [0.0] * 6 + [6.0, 0.0]), JS))
                    good_js.append((t, [0.5] * 6, [0.0] * 6, 0.01, 6.0))
                    return 12.5 in commands[robot]
                expected[robot] = dict(ft=good_ft, tactile=[(ms(0), 2, 2, "rgb8", px), (ms(33), 2, 2, "rgb8", bgr_as_rgb),
                                                            (ms(66), 3, 2, "mono8", bytes([7, 8, 9, 10, 11, 12]))],
                                       rgb=[(ms(0), 4, 3, "rgb8", rgb)], joints=good_js, gripper=good_js)
                wait_until(command_seen, 30, "the command to reach the gripper stream", every=0.1)
            # Every good ft/tactile/rgb/joints sample published (what follows bad input included).
            want = {f"temu/v1/{r}/sensor/{s}": len(expected[r][s]) for r in L["fleet"] for s in ("ft", "tactile", "rgb", "joints")}
            wait_until(lambda: all(seen.count(k) >= n for k, n in want.items()), 20, "ingest to publish every good sample")
            assert ing.alive(), "bad input must not stop the service"
            out = ing.stop()
            sub.undeclare()
            rec.stop()
    finally:
        router.stop()

    archive = tmp_path / "archive"
    for robot in L["fleet"]:
        ex = expected[robot]
        ft = read_stream(archive, robot, "ft")
        assert [r["seq"] for r in ft] == list(range(len(ex["ft"])))
        for r, (s, f, t) in zip(ft, ex["ft"], strict=True):
            assert r["stamp_ns"] == s
            assert (r["fx"], r["fy"], r["fz"], r["tx"], r["ty"], r["tz"]) == pytest.approx((*f, *t), abs=1e-6)
        tac = read_stream(archive, robot, "tactile")
        assert [(r["stamp_ns"], r["width"], r["height"], r["encoding"], r["data"]) for r in tac] == ex["tactile"]
        rgb = read_stream(archive, robot, "rgb")
        assert [(r["stamp_ns"], r["width"], r["height"], r["encoding"], r["data"]) for r in rgb] == ex["rgb"]
        joints = read_stream(archive, robot, "joints")
        assert len(joints) == len(ex["joints"])
        for r, (s, p, v, _, _) in zip(joints, ex["joints"]):
            assert r["stamp_ns"] == s and r["position"] == pytest.approx(p, abs=1e-5) and r["velocity"] == pytest.approx(v, abs=1e-6)
        grip = read_stream(archive, robot, "gripper")
        # Every JointState with the finger gives width (its position) and force (its effort), stamped by the
        # JointState; the command is 0 until the Float64 arrives, then 12.5.
        assert len(grip) == len(ex["gripper"])
        for r, (s, _, _, w, f) in zip(grip, ex["gripper"]):
            assert (r["stamp_ns"], r["width_m"], r["force_n"]) == (s, pytest.approx(w), pytest.approx(f))
        cmds = [r["command_force_n"] for r in grip]
        first = cmds.index(12.5)
        assert set(cmds[:first]) <= {0.0} and set(cmds[first:]) == {12.5}
        assert all(a["stamp_ns"] < b["stamp_ns"] for a, b in zip(grip, grip[1:]))

    # The shutdown summary: per topic and reason.
    for robot in L["fleet"]:
        prefix = f"/{robot}" if layout == "bridge" else ""
        line = lambda t: next(ln for ln in out.splitlines() if ln.strip().startswith(f"{prefix}{t} "))
        ft = line("/wrist/ft")
        assert "11 received, 7 published" in ft, ft
        for why in ("invalid_cdr", "truncated", "zero_stamp", "stamp_backwards"):
            assert f"1 dropped ({why})" in ft, ft
        assert "1 dropped (unsupported_encoding)" in line("/gelsight/image_raw")
        assert "1 dropped (invalid_image)" in line("/camera/main/compressed")
        js = line("/joint_states")
        assert "2 dropped (missing_joint)" in js and "1 no_velocity" in js, js
        assert re.search(r"1 received, 0 published, 1 held", line("/gripper/force_command"))
