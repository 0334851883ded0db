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
# The grip margin (`model.margin`, `probe.grip_margin`): log of a grip force (the measured one, GRIP_FORCE, and the
# command, GRIP_COMMAND; at least MARGIN_FORCE_N) minus log of the lift step's Fz (the object's weight, at least 0)
# plus MARGIN_WEIGHT_N — friction · grip force against weight is what holds the object, a difference on a log scale.
# MARGIN_WEIGHT_N keeps the log finite for light objects (the sensor's noise about their weight is ~0.2 N);
# MARGIN_FORCE_N for the open gripper.
GRIP_COMMAND = 14
MARGIN_FORCE_N = 1.0
MARGIN_WEIGHT_N = 0.1


def lift_timesteps(timestep_ns) -> int | None:
    """Timesteps from the closing to the lifted reading at a spec's `timestep_ns` (at least 1); None without one."""
    if not timestep_ns or timestep_ns <= 0:
        return None
    return max(1, int(round(LIFT_S * 1e9 / float(timestep_ns))))
