# TUM RGB-D benchmark, Freiburg 2 (fr2/*) Kinect colour camera. Source: calib/README.md.
# The fr2 images are distributed distorted: the coefficients below are OpenCV's k1 k2 p1 p2 k3 (TUM's d0..d4).
model: pinhole
width: 640
height: 480
fx: 520.9
fy: 521.0
cx: 325.1
cy: 249.7
distortion: [0.2312, -0.7849, -0.0033, -0.0001, 0.9172]
fps: 30
depth_scale: 5000
rgbd_baseline: 0.0768   # virtual stereo baseline, m: ORB-SLAM's TUM settings' bf = 40 px over fx
