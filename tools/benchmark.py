#!/usr/bin/env python3
"""Thin wrapper: ``python tools/benchmark.py [SUITE] [options]`` is ``vslam bench [SUITE] [options]``."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vslam.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
