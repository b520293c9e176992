"""``vslam graph optimize``: output file, printed summary, plot, one-line errors with exit code 2."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vslam.cli import main
from vslam.graph import read_g2o
from vslam.transforms import se2_compose

TEXTBOOK = """VERTEX_SE2 0 0.0 0.0 0.0
VERTEX_SE2 1 1.0 2.0 0.1
VERTEX_SE2 2 2.0 4.0 0.2
EDGE_SE2 0 1 1.0 2.0 0.1 1.0 0.0 0.0 1.0 0.0 1.0
EDGE_SE2 1 2 1.0 2.0 0.1 1.0 0.0 0.0 1.0 0.0 1.0
"""


def test_optimize_textbook(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src, out, png = tmp_path / "in.g2o", tmp_path / "out.g2o", tmp_path / "plot.png"
    src.write_text(TEXTBOOK)
    assert main(["graph", "optimize", str(src), "--out", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    for word in ("chi2", "initial", "final", "iterations", "time", "gauge", "fixed pose(s) 0"):
        assert word in text
    g = read_g2o(out)
    step = np.array([1.0, 2.0, 0.1])
    np.testing.assert_array_equal(g.vertices[0].values, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(g.vertices[2].values, se2_compose(step, step), atol=1e-12)
    assert g.edges == read_g2o(src).edges and g.fixed == ()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("robust", ["huber", "cauchy", "gnc"])
def test_optimize_robust_se3(robust: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src, out = tmp_path / "in.g2o", tmp_path / "out.g2o"
    lines = [f"VERTEX_SE3:QUAT {k} {k * 1.0} 0.0 0.0 0.0 0.0 0.0 1.0" for k in range(4)]
    info = " ".join(["100.0", "0", "0", "0", "0", "0", "100.0", "0", "0", "0", "0", "100.0", "0", "0", "0",
                     "400.0", "0", "0", "400.0", "0", "400.0"])
    for i, j in [(0, 1), (1, 2), (2, 3), (0, 2), (1, 3)]:
        lines.append(f"EDGE_SE3:QUAT {i} {j} {j - i:.1f} 0 0 0 0 0 1 {info}")
    lines.append(f"EDGE_SE3:QUAT 0 3 -5.0 4.0 1.0 0 0 0.7071067811865476 0.7071067811865476 {info}")
    lines.append("FIX 0")
    src.write_text("\n".join(lines) + "\n")
    assert main(["graph", "optimize", str(src), "--out", str(out), "--robust", robust]) == 0
    text = capsys.readouterr().out
    assert f"robust: {robust}" in text and "gauge" not in text
    g = read_g2o(out)
    assert g.fixed == (0,)
    err = max(np.abs(np.array(v.values[:3]) - [k, 0, 0]).max() for k, v in enumerate(g.vertices))
    assert main(["graph", "optimize", str(src), "--out", str(tmp_path / "plain.g2o")]) == 0
    plain = read_g2o(tmp_path / "plain.g2o")
    err_plain = max(np.abs(np.array(v.values[:3]) - [k, 0, 0]).max() for k, v in enumerate(plain.vertices))
    assert err < 0.5 * err_plain  # Huber only bounds the pull of a gross outlier
    if robust != "huber":
        assert err < 0.02
    if robust == "gnc":
        assert "1 edges rejected" in text


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("VERTEX_SE2 0 0 0 0\nVERTEX_FOO 1 0 0 0\n", ":2: unknown tag"),
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 9 1 0 0 1 0 0 1 0 1\n", ":2: edge 0 -> 9 refers to missing vertex"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 0 0 1\n", ":3: information"),
    ],
)
def test_bad_file_exit_2_one_line(
    text: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = tmp_path / "bad.g2o"
    src.write_text(text)
    assert main(["graph", "optimize", str(src), "--out", str(tmp_path / "o.g2o")]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "o.g2o").exists()


def test_bad_options_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "in.g2o"
    src.write_text(TEXTBOOK)
    args = ["graph", "optimize", str(src), "--out", str(tmp_path / "o.g2o")]
    assert main([*args, "--robust", "gnc", "--method", "isam2"]) == 2
    assert main([*args, "--max-iterations", "0"]) == 2
    assert main(["graph", "optimize", str(tmp_path / "absent.g2o"), "--out", str(tmp_path / "o.g2o")]) == 2
    assert capsys.readouterr().err.count("\n") == 3


def test_isam2_method(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src, out = tmp_path / "in.g2o", tmp_path / "out.g2o"
    src.write_text(TEXTBOOK)
    assert main(["graph", "optimize", str(src), "--out", str(out), "--method", "isam2"]) == 0
    assert "method      isam2" in capsys.readouterr().out
    np.testing.assert_allclose(read_g2o(out).vertices[1].values, (1.0, 2.0, 0.1), atol=1e-9)
