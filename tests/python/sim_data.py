"""A small real dataset for the training package's command tests: `temu sim` → `temu dataset build`."""

import os
import subprocess
from pathlib import Path

TEMU = os.environ.get("TEMU_BIN", "temu")


def built_dataset(root: Path, seed: int, episodes: int = 40) -> Path:
    """Simulates `episodes` episodes with `seed` into `root/archive` and builds `root/ds` from them (split seed 0)."""
    archive, ds = root / "archive", root / "ds"
    subprocess.run([TEMU, "sim", "--episodes", str(episodes), "--seed", str(seed), "--out", str(archive)], check=True,
                   capture_output=True)
    subprocess.run([TEMU, "dataset", "build", "--archive", str(archive), "--out", str(ds), "--seed", "0"], check=True,
                   capture_output=True)
    return ds
