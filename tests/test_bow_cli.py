"""``vslam vocab train / info``: a trained file, its description, one-line errors with exit code 2."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.bow import Vocabulary
from vslam.cli import main


def images(folder: Path, n: int = 3) -> Path:
    """``n`` textured 320x240 images (blurred noise) in ``folder``."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (5, 5), 1.5)
        cv2.imwrite(str(folder / f"{i:03d}.png"), img)
    return folder


def test_train_and_info(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = images(tmp_path / "img")
    (folder / "broken.png").write_bytes(b"not an image")
    out = tmp_path / "v.npz"
    code = main(["vocab", "train", str(folder), "--out", str(out), "--k", "5", "--depth", "3", "--features",
                 "300"])
    assert code == 0
    captured = capsys.readouterr()
    assert "skipped 1 unreadable" in captured.err
    v = Vocabulary.load(out)
    assert (v.k, v.depth) == (5, 3) and v.n_words > 50
    assert "3 images" in v.provenance and "seed=0" in v.provenance
    assert main(["vocab", "info", str(out)]) == 0
    text = capsys.readouterr().out
    for word in ("k           5", "depth       3", "nodes", "words", "provenance"):
        assert word in text


@pytest.mark.parametrize("argv, message", [
    (["train", "{tmp}/nothing-here", "--out", "{tmp}/v.npz"], "no such file or folder"),
    (["train", "{tmp}/*.jpg", "--out", "{tmp}/v.npz"], "no images"),
    (["train", "{tmp}", "--out", "{tmp}/missing/v.npz"], "folder does not exist"),
    (["info", "{tmp}/none.npz"], "no such file"),
])
def test_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str],
                         message: str) -> None:
    assert main(["vocab"] + [a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_info_of_a_foreign_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "ORBvoc.txt"
    path.write_text("10 6 0 0\n1 2 3\n")
    assert main(["vocab", "info", str(path)]) == 2
    assert "ORBvoc.txt:2: expected 35 numbers" in capsys.readouterr().err
