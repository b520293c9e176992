# KITTI odometry, sequences 03: left gray camera cam0 (image_0), rectified. Source: calib/README.md.
# Values of P0 in the sequences' calib.txt; the images are rectified, hence no distortion.
model: pinhole
width: 1242
height: 375
fx: 721.5377
fy: 721.5377
cx: 609.5593
cy: 172.854
distortion: []
fps: 10
# Pose of cam0 in cam1 (the right gray camera, image_1), row-major 4x4: translation P1[0,3] / fx = -387.5744 / 721.5377
# (baseline 0.5372 m), no rotation (rectified pair).
cam1_from_cam0: [1.0, 0.0, 0.0, -0.537150588, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
