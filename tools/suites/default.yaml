# Default benchmark suite of `vslam bench` (see vslam/bench/suite.py for the keys).
# Paths are relative to this file's folder when they exist there, otherwise to the root (the checkout
# `vslam bench` runs from, or its --root);
# entries whose path is missing (e.g. no ../shared/data on this machine) are skipped with a note.
- name: tum_fr3_teddy_sample
  path: datasets/tum_fr3_teddy_sample
  camera: calib/tum_fr3.yaml
  mode: mono
  align: sim3
- name: tum_fr3_teddy
  path: ../shared/data/tum_fr3_teddy
  camera: calib/tum_fr3.yaml
  mode: mono
  align: sim3
- name: kitti_07
  path: ../shared/data/kitti_07/sequences/07
  groundtruth: ../shared/data/kitti_07/poses/07.txt
  camera: calib/kitti_04-12.yaml
  mode: mono
  align: sim3
