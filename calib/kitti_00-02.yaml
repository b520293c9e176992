# KITTI odometry, sequences 00-02: left gray camera cam0 (image_0), rectified. Source: calib/README.md.
# Values of P0 in the sequences' calib.txt; the images are rectified, hence no distortion.
model: pinhole
width: 1241
height: 376
fx: 718.856
fy: 718.856
cx: 607.1928
cy: 185.2157
distortion: []
fps: 10
# Pose of cam0 in cam1 (the right gray camera, image_1), row-major 4x4: translation P1[0,3] / fx = -386.1448 / 718.856
# (baseline 0.5372 m), no rotation (rectified pair).
cam1_from_cam0: [1.0, 0.0, 0.0, -0.537165719, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
