"""TEMU training package: reads `temu dataset build` output, trains the seeds' models, exports ONNX."""

INPUT_ORDER = ("tactile", "rgb", "side_cam", "top_cam", "ft", "proprio")
IMAGE_INPUTS = ("tactile", "rgb", "side_cam", "top_cam")
