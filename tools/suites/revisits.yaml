# Revisits suite of `vslam bench` (issue 11): real sequences edited to lose tracking and come back
# (vslam/sources/edit.py; the keys in vslam/bench/suite.py). Every edited entry is evaluated against the run's
# own groundtruth.tum: the ground truth of each fed frame's source frame, at its re-timed timestamp.
#   vslam bench tools/suites/revisits.yaml --table docs/benchmarks_revisits.md
# With --peer-python, ORB-SLAM3 runs the entries it can edit the same way: the plain ones and the palindrome
# (its --jump-back N is another edit, and it has no reverse or blackout).
# Entries whose path is missing (no ../shared/data on this machine) are skipped with a note.
- name: tum_fr3_teddy
  path: ../shared/data/tum_fr3_teddy
  camera: calib/tum_fr3.yaml
  mode: mono
  align: sim3
- name: tum_fr3_teddy_palindrome       # 0..199, then 198..0: the way back is a revisit of every place
  path: ../shared/data/tum_fr3_teddy
  camera: calib/tum_fr3.yaml
  mode: mono
  align: sim3
  edit: {palindrome: true}
- name: tum_fr3_teddy_jump_140_60      # 0..140, then 60..199: relocalize at the cut
  path: ../shared/data/tum_fr3_teddy
  camera: calib/tum_fr3.yaml
  mode: mono
  align: sim3
  edit: {jump_back: [140, 60]}
- name: tum_fr3_teddy_blackout_100_15  # frames 100..114 black: relocalize after them
  path: ../shared/data/tum_fr3_teddy
  camera: calib/tum_fr3.yaml
  mode: mono
  align: sim3
  edit: {blackout: [100, 15]}
- name: kitti_07_reversed              # 159..0: driving backwards (the ground truth of groundtruth.tum)
  path: ../shared/data/kitti_07/sequences/07
  camera: calib/kitti_04-12.yaml
  mode: mono
  align: sim3
  edit: {reverse: true}
