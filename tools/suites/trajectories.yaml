# Evaluation-only suite: published estimates against their ground truth (../shared/data/trajectories,
# evo's test data, GPL-3: tests only). `vslam bench tools/suites/trajectories.yaml --no-table` checks the
# evaluation path of the bench without running SLAM.
- name: fr1_xyz_orb_kf_mono
  groundtruth: ../shared/data/trajectories/tum_kitti_euroc_samples/freiburg1_xyz-groundtruth.txt
  estimate: ../shared/data/trajectories/tum_kitti_euroc_samples/freiburg1_xyz-ORB_kf_mono.txt
  align: sim3
- name: fr1_xyz_rgbdslam
  groundtruth: ../shared/data/trajectories/tum_kitti_euroc_samples/freiburg1_xyz-groundtruth.txt
  estimate: ../shared/data/trajectories/tum_kitti_euroc_samples/freiburg1_xyz-rgbdslam.txt
  align: se3
  frames: 798
- name: fr2_desk_orb
  groundtruth: ../shared/data/trajectories/tum_kitti_euroc_samples/fr2_desk_groundtruth.txt
  estimate: ../shared/data/trajectories/tum_kitti_euroc_samples/fr2_desk_ORB.txt
  align: se3
  allow_duplicates: true
- name: kitti_00_orb
  groundtruth: ../shared/data/trajectories/tum_kitti_euroc_samples/KITTI_00_gt.txt
  estimate: ../shared/data/trajectories/tum_kitti_euroc_samples/KITTI_00_ORB.txt
  align: se3
  kitti: true
- name: euroc_v102
  groundtruth: ../shared/data/trajectories/tum_kitti_euroc_samples/V102_groundtruth.csv
  estimate: ../shared/data/trajectories/tum_kitti_euroc_samples/V102.txt
  align: se3
  allow_duplicates: true
