# Stereo benchmark suite of `vslam bench` (see vslam/bench/suite.py for the keys), evaluated with an SE3 alignment
# (metric scale: no scale is fitted). docs/stereo.md has the figures.
# The synthetic rectified pair (exact ground truth, no image noise) is generated first, from the repository root:
#   python tools/make_rgbd_sequence.py --stereo --out out/stereo_desk     # desk_plane, 752x480, 120 frames
# Entries whose path is missing (not generated yet) are skipped with a note.
# euroc_v101_static: 40 frames of a static MAV (2.7 mm of ground-truth motion), cam0 / cam1 rectified from their
# sensor.yaml; its state_groundtruth_estimate0 has no data.csv, so the ground truth is the TUM-format V1_01 file
# there (body frame: for this static camera the body-to-cam0 lever arm moves it by about 0.1 mm).
- name: stereo_desk
  path: out/stereo_desk/sequences/00
  mode: stereo
  align: se3
- name: euroc_v101_static_stereo
  path: ../shared/data/euroc_v101_static
  mode: stereo
  align: se3
  groundtruth: ../shared/data/euroc_v101_static/mav0/state_groundtruth_estimate0/groundtruth_V101_tum_from_evo.txt
