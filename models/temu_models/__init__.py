"""TEMU training package: reads `temu dataset build` output, trains the seeds' models, exports ONNX."""

INPUT_ORDER = ("tactile", "rgb", "side_cam", "top_cam", "ft", "proprio")
IMAGE_INPUTS = ("tactile", "rgb", "side_cam", "top_cam")

# The F/T lift step (`probe.lift_step` in numpy, `models.lift_step` in the graph for `model.lift`): the gripper has
# closed at the first present timestep whose measured grip force (proprio channel GRIP_FORCE, schemas' PROPRIO
# layout) is at least CLOSED_N; the object is off the table LIFT_S later (the simulator lifts it over the 2 s after
# closing).
GRIP_FORCE = 13
CLOSED_N = 1.0
LIFT_S = 2.0


def lift_timesteps(timestep_ns) -> int | None:
    """Timesteps from the closing to the lifted reading at a spec's `timestep_ns` (at least 1); None without one."""
    if not timestep_ns or timestep_ns <= 0:
        return None
    return max(1, int(round(LIFT_S * 1e9 / float(timestep_ns))))
