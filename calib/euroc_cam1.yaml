# EuRoC MAV dataset, VI-Sensor cam1 (right, MT9M034), from mav0/cam1/sensor.yaml. Source: calib/README.md.
model: pinhole
width: 752
height: 480
fx: 457.587
fy: 456.134
cx: 379.999
cy: 255.238
distortion: [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]
fps: 20
# The stereo pair's extrinsics, the same numbers as in euroc_cam0.yaml: the pose of cam0 in cam1 (row-major 4x4),
# inverse(T_BS of cam1) @ T_BS of cam0. (Here "cam1" is this camera.)
cam1_from_cam0: [0.999997256478, 0.00231206719242, 0.000376008102416, -0.110073808127,
                 -0.00231713572328, 0.999898048507, 0.0140898358466, 0.000399121547014,
                 -0.000343393120524, -0.0140906684527, 0.999900662638, -0.000853702503358,
                 0.0, 0.0, 0.0, 1.0]
# Pose of this camera in the body (IMU) frame: T_BS of sensor.yaml, row-major 4x4 (kept as an extra key).
body_from_cam: [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556,
                0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024,
                -0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038,
                0.0, 0.0, 0.0, 1.0]
