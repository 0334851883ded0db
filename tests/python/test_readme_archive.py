"""The README's archive-reading example (pyarrow, DuckDB, polars; no TEMU code) runs as written on a fresh
archive and gives what the manifest says; and the one-glob DuckDB query the README warns about fails as it says."""

import json
import os
import re
import subprocess
from pathlib import Path

import duckdb
import pytest

ROOT = Path(__file__).resolve().parents[2]
TEMU = os.environ.get("TEMU_BIN", str(Path.home() / ".cache/temu/target/release/temu"))


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("readme") / "archive"
    subprocess.run([TEMU, "sim", "--episodes", "2", "--robots", "2", "--seed", "4", "--out", str(out)], check=True,
                   capture_output=True)
    return out


def readme_block() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"```python\n(# readme-example: reading an archive\n.*?)```", text, re.S)
    assert m, "the README's archive example is gone"
    return m.group(1)


def test_the_readme_example_runs_as_written(archive):
    code = readme_block()
    assert 'ARCHIVE = "DIR"' in code
    scope: dict = {}
    exec(compile(code.replace('ARCHIVE = "DIR"', f"ARCHIVE = {str(archive)!r}"), "README.md", "exec"), scope)
    manifest = json.loads((archive / "manifest.json").read_text())
    robots = manifest["robots"]
    assert scope["ft"].num_rows == robots["r0"]["streams"]["ft"]["messages"]
    assert scope["episodes"].num_rows == 4
    assert [(r, n) for r, n, _ in scope["ft_per_robot"]] == [(r, robots[r]["streams"]["ft"]["messages"]) for r in sorted(robots)]
    assert len(scope["labels"]) == 4 and {r for r, _, _ in scope["labels"]} == set(robots)
    joints = scope["joints_per_robot"]
    assert joints["robot"].to_list() == sorted(robots)
    assert joints["len"].to_list() == [robots[r]["streams"]["joints"]["messages"] for r in sorted(robots)]


def test_one_glob_over_the_whole_archive_fails_as_the_readme_says(archive):
    with pytest.raises(duckdb.Error, match="(?i)hive partition"):
        duckdb.sql(f"SELECT count(*) FROM read_parquet('{archive}/**/*.parquet', hive_partitioning=true)").fetchall()
