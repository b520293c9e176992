# KITTI odometry, sequences 04-12: left gray camera cam0 (image_0), rectified. Source: calib/README.md.
# Values of P0 in the sequences' calib.txt; the images are rectified, hence no distortion.
model: pinhole
width: 1226
height: 370
fx: 707.0912
fy: 707.0912
cx: 601.8873
cy: 183.1104
distortion: []
fps: 10
# Pose of cam0 in cam1 (the right gray camera, image_1), row-major 4x4: translation P1[0,3] / fx = -379.8145 / 707.0912
# (baseline 0.5372 m), no rotation (rectified pair).
cam1_from_cam0: [1.0, 0.0, 0.0, -0.537150653, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
