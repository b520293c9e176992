"""``vslam bench --sweep KEY=V1,V2,...``: values of a SlamConfig field, their runs and the table with one column
per value (serial runs; on Ray the runs are the same commands)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from vslam.bench import SuiteEntry, bench, parse_sweep, plan, run_command
from vslam.bench.launch import slam_settings
from vslam.bench.sweep import parse_settings
from vslam.cli import main
from vslam.errors import InputError
from vslam.slam.config import SlamConfig

pytestmark = pytest.mark.xdist_group("servers")
"""These tests start servers and process trees (viser, a local Ray instance): they run one after another on one
xdist worker (``--dist loadgroup``), not beside each other, where each slowed the other past its timeouts."""

REPO_ROOT = Path(__file__).resolve().parents[1]
SAMPLE = REPO_ROOT / "datasets" / "tum_fr3_teddy_sample"


def test_sweep_values_take_the_field_s_type() -> None:
    s = parse_sweep("n_features=500, 1000,2000")
    assert s.key == "n_features" and [x.value for x in s.settings] == [500, 1000, 2000]
    assert s.labels == ("n_features=500", "n_features=1000", "n_features=2000")
    assert [x.value for x in parse_sweep("ratio=0.8,0.9").settings] == [0.8, 0.9]
    assert [x.value for x in parse_sweep("vocabulary=none,a/b.npz").settings] == [None, "a/b.npz"]
    assert parse_sweep("vocabulary=a/b.npz").settings[0].folder == "vocabulary=a_b.npz"
    assert parse_sweep("n_features=500").settings[0].argument == "n_features=500"


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("n_feature=1,2", "'n_feature' is not a SlamConfig field (did you mean n_features"),
        ("n_features", "wants KEY=V1,V2"),
        ("n_features=500,x", "'x' is not an integer"),
        ("ratio=0.5,high", "'high' is not a number"),
        ("n_features=500,,1000", "empty value"),
        ("n_features=500,500", "repeated value 500"),
        ("ratio=1,1.0", "repeated value"),
        ("seed=1,2", "cannot be swept"),
    ],
)
def test_bad_sweeps_are_one_line_errors(spec: str, match: str) -> None:
    with pytest.raises(InputError, match=re.escape(match)) as info:
        parse_sweep(spec)
    assert "\n" not in str(info.value)


def test_bad_sweep_on_the_command_line_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    suite = tmp_path / "suite.yaml"
    suite.write_text(f"- {{name: a, path: {SAMPLE}}}\n")
    assert main(["bench", str(suite), "--sweep", "n_features=many", "--no-table", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--sweep n_features: 'many' is not an integer" in err
    assert not (tmp_path / "o").exists()


def test_a_setting_overrides_the_run_s_settings_in_its_block() -> None:
    default = SlamConfig.for_image(640, 480, seed=3)
    with slam_settings(parse_settings(["n_features=321", "ratio=0.5"])):
        c = SlamConfig.for_image(640, 480, seed=3, n_features=999)
        assert (c.n_features, c.ratio, c.seed) == (321, 0.5, 3)
    assert SlamConfig.for_image(640, 480, seed=3) == default
    with pytest.raises(InputError, match="not SLAMCONFIG_FIELD=JSON_VALUE"):
        parse_settings(["nope=1"])


def test_sweep_runs_are_planned_per_value_and_launched_with_their_setting(tmp_path: Path) -> None:
    a, b = SuiteEntry("a", tmp_path), SuiteEntry("b", tmp_path, runs=1)
    sweep = parse_sweep("n_features=500,1000")
    order = [(s.row, s.run) for s in plan([a, b], None, sweep)]
    assert order == [("a [n_features=500]", 1), ("a [n_features=1000]", 1), ("b [n_features=500]", 1),
                     ("b [n_features=1000]", 1), ("a [n_features=500]", 2), ("a [n_features=1000]", 2),
                     ("a [n_features=500]", 3), ("a [n_features=1000]", 3)]
    cmd = run_command(a, 1, tmp_path / "o", setting=sweep.settings[0])
    assert cmd[1:6] == ["-m", "vslam.bench.launch", "--set", "n_features=500", "run"]
    assert run_command(a, 1, tmp_path / "o")[1:4] == ["-m", "vslam", "run"]  # outside a sweep: plain vslam run


def test_a_sweep_runs_each_value_and_tables_one_column_per_value(tmp_path: Path) -> None:
    suite = tmp_path / "suite.yaml"
    suite.write_text(f"- {{name: s, path: {SAMPLE}, max_frames: 30, extra_args: [--sync]}}\n")
    result = bench(suite, root=REPO_ROOT, runs=1, out=tmp_path / "out", table=tmp_path / "b.md",
                   sweep="n_features=400,1200", progress=False)
    assert [(r.name, r.runs, r.failed) for r in result.rows] == [("s [n_features=400]", 1, 0),
                                                                  ("s [n_features=1200]", 1, 0)]
    for n in (400, 1200):
        run = tmp_path / "out" / "s" / f"n_features={n}" / "run1"
        assert json.loads((run / "map" / "config.json").read_text())["n_features"] == n  # what the SLAM ran with
    lines = result.table.splitlines()
    assert lines[0] == "| sequence | metric | n_features=400 | n_features=1200 |"
    ate = next(ln for ln in lines if ln.startswith("| s | ATE"))
    cells = [c.strip() for c in ate.strip("|").split("|")]
    assert len(cells) == 4 and all(float(c) < 0.05 for c in cells[2:])
    assert "| s [n_features=400] | mono |" in result.table  # the full table below
    kf = [json.loads((tmp_path / "out" / "s" / f"n_features={n}" / "run1" / "summary.json").read_text())
          ["landmarks"] for n in (400, 1200)]
    assert kf[0] < kf[1]  # fewer features, fewer landmarks: the setting reached the run
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    assert results["sweep"] == {"key": "n_features", "values": ["400", "1200"]}
    assert list(results["runs"]) == ["s [n_features=400]", "s [n_features=1200]"]
    assert "| sequence | metric | n_features=400 | n_features=1200 |" in (tmp_path / "b.md").read_text()
