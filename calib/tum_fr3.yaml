# TUM RGB-D benchmark, Freiburg 3 (fr3/*) Asus Xtion colour camera. Source: calib/README.md.
# The fr3 images are distributed already undistorted (factory calibration), hence no distortion.
model: pinhole
width: 640
height: 480
fx: 535.4
fy: 539.2
cx: 320.1
cy: 247.6
distortion: []
fps: 30
depth_scale: 5000
rgbd_baseline: 0.0747   # virtual stereo baseline, m: ORB-SLAM's TUM settings' bf = 40 px over fx
