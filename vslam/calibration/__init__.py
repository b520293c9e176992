"""Camera calibration from chessboard / ChArUco images: detection, mono and stereo calibration, reports,
and camera files in other tools' formats.
The command line is :mod:`vslam.calibration.cli` (``vslam calibrate``)."""
