"""A TEMU archive is readable by pyarrow alone: hive partitions, documented columns."""

import json
import os
import subprocess
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

TEMU = os.environ.get("TEMU_BIN", "temu")


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "archive"
    subprocess.run([TEMU, "sim", "--episodes", "3", "--robots", "2", "--seed", "3", "--out", str(out)], check=True)
    return out


def test_counts_match_the_manifest(archive: Path):
    manifest = json.loads((archive / "manifest.json").read_text())
    assert manifest["format"] == "temu-archive"
    for robot, summary in manifest["robots"].items():
        for stream, count in summary["streams"].items():
            table = ds.dataset(archive / f"robot={robot}" / f"stream={stream}", format="parquet").to_table()
            assert table.num_rows == count["messages"], (robot, stream)


def test_hive_partitions_and_image_layout(archive: Path):
    # Every data file lives under robot=<id>/stream=<name> or episodes/robot=<id>.
    files = [p.relative_to(archive) for p in archive.rglob("*.parquet")]
    assert files and all(p.parts[0].startswith(("robot=", "episodes")) for p in files)
    assert not [p for p in archive.rglob("*") if p.name.startswith(".")], "no temporary files left"
    tactile = ds.dataset(archive / "robot=r1" / "stream=tactile", format="parquet").to_table()
    assert tactile.schema.field("data").type == "binary"
    w, h = tactile["width"][0].as_py(), tactile["height"][0].as_py()
    assert tactile["encoding"][0].as_py() == "rgb8"
    assert all(len(b) == w * h * 3 for b in tactile["data"].to_pylist()[:50])
    seq = tactile["seq"].to_numpy()
    assert (seq[1:] > seq[:-1]).all(), "rows are in source order"


def test_episodes_table_labels(archive: Path):
    eps = ds.dataset(archive / "episodes", format="parquet", partitioning="hive").to_table()
    assert eps.num_rows == 6
    assert set(eps["robot"].to_pylist()) == {"r0", "r1"}
    for row in eps.to_pylist():
        if row["stability_outcome"] is None:
            assert row["unstable"] is None
        else:
            assert row["unstable"] == (row["stability_outcome"] != "pass")
        if row["slip_onset_ns"] is not None:
            assert row["unstable"] is True
            assert row["stability_start_ns"] <= row["slip_onset_ns"] < row["retract_start_ns"]


def test_joint_states_and_events_columns(archive: Path):
    joints = pq.read_table(next((archive / "robot=r0" / "stream=joints").glob("part-*.parquet")))
    assert joints.schema.field("position").type.list_size == 6
    events = ds.dataset(archive / "robot=r0" / "stream=events", format="parquet").to_table()
    kinds = set(events["kind"].to_pylist())
    assert kinds == {"phase_start", "phase_outcome", "ground_truth", "slip_state"}
    truth = events.filter(pc.equal(events["kind"], "ground_truth"))
    assert truth.num_rows == 3
    # The slip state: once at each episode's start (not slipping), then at every change; `slipping` set on
    # exactly those rows.
    slips = events.filter(pc.equal(events["kind"], "slip_state"))
    assert slips["slipping"].null_count == 0
    assert events.filter(pc.not_equal(events["kind"], "slip_state"))["slipping"].null_count == events.num_rows - slips.num_rows
    per_episode = {}
    for r in slips.to_pylist():
        per_episode.setdefault(r["episode"], []).append((r["stamp_ns"], r["slipping"]))
    assert len(per_episode) == 3
    for states in per_episode.values():
        states.sort()
        assert states[0][1] is False
        assert all(a[1] != b[1] for a, b in zip(states, states[1:])), "each event is a change"
