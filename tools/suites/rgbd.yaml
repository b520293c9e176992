# RGB-D benchmark suite of `vslam bench` (see vslam/bench/suite.py for the keys): the TUM teddy frames with their
# registered depth images, evaluated with an SE3 alignment (metric scale: no scale is fitted). The peer
# (ORB-SLAM3, --peer-python) runs the same entry with `run_peer.py --mode rgbd`.
# Paths are relative to this file's folder when they exist there, otherwise to the root (the checkout
# `vslam bench` runs from, or its --root); entries whose path is missing are skipped with a note.
- name: tum_fr3_teddy_rgbd
  path: ../shared/data/tum_fr3_teddy
  camera: calib/tum_fr3.yaml
  mode: rgbd
  align: se3
- name: tum_fr3_teddy_sample_rgbd
  path: datasets/tum_fr3_teddy_sample
  camera: calib/tum_fr3.yaml
  mode: rgbd
  align: se3
