# TUM RGB-D benchmark, Freiburg 1 (fr1/*) Kinect colour camera. Source: calib/README.md.
# The fr1 images are distributed distorted: the coefficients below are OpenCV's k1 k2 p1 p2 k3 (TUM's d0..d4).
model: pinhole
width: 640
height: 480
fx: 517.3
fy: 516.5
cx: 318.6
cy: 255.3
distortion: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]
fps: 30
depth_scale: 5000
rgbd_baseline: 0.0773   # virtual stereo baseline, m: ORB-SLAM's TUM settings' bf = 40 px over fx
