"""Calibration acceptance numbers on the real sets in ../shared/data; writes docs/benchmarks_calibration.md.

    .venv/bin/python tools/bench_calibration.py [--data ../shared/data] [--out docs/benchmarks_calibration.md]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vslam.calibration.boards import parse_board  # noqa: E402
from vslam.calibration.calibrate import CalibrationOptions, calibrate, split_half  # noqa: E402
from vslam.calibration.detect import detect_views  # noqa: E402
from vslam.calibration.formats import read_opencv  # noqa: E402
from vslam.calibration.stereo import calibrate_stereo  # noqa: E402


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _pct(a: float, b: float) -> float:
    return (a - b) / b * 100.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "benchmarks_calibration.md"))
    args = ap.parse_args()
    data = Path(args.data)
    lines = ["# Calibration benchmarks", "", f"Commit `{_commit()}`; data `{data}`; produced by "
             "`tools/bench_calibration.py`.", ""]

    # --- OpenCV stereo samples, left: against left_intrinsics.yml
    cv = data / "calib_opencv_stereo_9x6"
    left = sorted(str(p) for p in cv.glob("left*.jpg"))
    right = [p.replace("/left", "/right") for p in left]
    ref = read_opencv(cv / "left_intrinsics.yml")[0]
    b25 = parse_board("chessboard:9x6:0.025")
    lines += ["## OpenCV samples left01-14 vs `left_intrinsics.yml` (FIX_ASPECT_RATIO)", "",
              "| pipeline | RMS px | fx % | fy % | cx % | cy % | outliers |",
              "|---|---:|---:|---:|---:|---:|---|"]
    runs = [("OpenCV's: 11 px subpix window, all views kept", 11, False),
            ("default: spacing-sized window, outliers dropped", 0, True)]
    for label, win, drop in runs:
        d = detect_views(left, b25, subpix_window=win)
        opts = CalibrationOptions(fix_aspect_ratio=True, drop_outliers=drop)
        r = calibrate(d.detections, d.image_size, opts)
        pct = [f"{_pct(getattr(r.camera, k), getattr(ref, k)):+.3f}" for k in ("fx", "fy", "cx", "cy")]
        outl = ", ".join(Path(n).name for n in r.outlier_views) or "none"
        lines.append(f"| {label} | {r.rms_px:.3f} | {' | '.join(pct)} | {outl} |")
    ls, rs = detect_views(left, b25), detect_views(right, b25)
    s = calibrate_stereo(left, right, ls, rs, CalibrationOptions(fix_aspect_ratio=True))
    lines += ["", f"Stereo: {len(s.pairs)} pairs, baseline {s.baseline_m * 1000:.2f} mm, split halves "
              f"{s.split_baselines_m[0] * 1000:.2f} / {s.split_baselines_m[1] * 1000:.2f} mm "
              f"(**{s.baseline_split_diff_pct:.2f} %**), epipolar RMS **{s.epipolar_rms_px:.3f} px**.", ""]

    # --- split-half vs 3 sigma on the other sets
    lines += ["## Split-half check (|A - B| / sqrt(sA^2 + sB^2))", "",
              "| set | model | RMS px | fx | fy | cx | cy | within 3 sigma | max proj. diff (covered) px |",
              "|---|---|---:|---:|---:|---:|---:|---|---:|"]
    sets = [("ximea", data / "calib_stereo_ximea_9x6", "left*.jpg", "chessboard:9x6:0.025",
             [("pinhole-radtan", CalibrationOptions()), ("rational", CalibrationOptions(rational=True))]),
            ("fisheye", data / "calib_fisheye_stereo_9x6" / "imgs", "left*.jpg", "chessboard:9x6:0.02423",
             [("fisheye", CalibrationOptions(model="fisheye"))])]
    for name, folder, pattern, board, models in sets:
        lp = sorted(str(p) for p in folder.glob(pattern))
        rp = [p.replace("/left", "/right") for p in lp]
        det = {"left": detect_views(lp, parse_board(board)), "right": detect_views(rp, parse_board(board))}
        for label, opts in models:
            for side, d in det.items():
                r = calibrate(d.detections, d.image_size, opts, d.rejected)
                c = split_half(r, d.detections)
                sig = " | ".join(f"{c.sigmas[k]:.2f}" for k in ("fx", "fy", "cx", "cy"))
                ok = "yes" if c.within_3_sigma else "NO"
                lines.append(f"| {name} {side} | {label} | {r.rms_px:.3f} | {sig} | {ok} | "
                             f"{c.max_projection_diff_covered_px:.2f} |")
            st = calibrate_stereo(lp, rp, det["left"], det["right"], opts)
            lines.append(f"| {name} stereo | {label} | {st.rms_px:.3f} | baseline "
                         f"{st.baseline_m * 1000:.2f} mm, split {st.baseline_split_diff_pct:.2f} % | "
                         f"epipolar | {st.epipolar_rms_px:.3f} px | | | |")
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
