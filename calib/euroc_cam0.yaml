# EuRoC MAV dataset, VI-Sensor cam0 (left, MT9M034), from mav0/cam0/sensor.yaml. Source: calib/README.md.
model: pinhole
width: 752
height: 480
fx: 458.654
fy: 457.296
cx: 367.215
cy: 248.375
distortion: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
fps: 20
# Pose of cam0 in cam1 (row-major 4x4): inverse(T_BS of cam1) @ T_BS of cam0; baseline 0.1101 m.
cam1_from_cam0: [0.999997256478, 0.00231206719242, 0.000376008102416, -0.110073808127,
                 -0.00231713572328, 0.999898048507, 0.0140898358466, 0.000399121547014,
                 -0.000343393120524, -0.0140906684527, 0.999900662638, -0.000853702503358,
                 0.0, 0.0, 0.0, 1.0]
# Pose of this camera in the body (IMU) frame: T_BS of sensor.yaml, row-major 4x4 (kept as an extra key).
body_from_cam: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
                0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
                -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
                0.0, 0.0, 0.0, 1.0]
