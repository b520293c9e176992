# Synthetic stress suite of `vslam bench` (issue 10): rendered sequences with exact ground truth.
# Generate the folders first, from the repository root:
#   python tools/make_stress_suite.py --out out/stress
# then: vslam bench tools/suites/stress.yaml
# Entries whose folder is missing (not generated yet) are skipped with a note. See tools/make_stress_suite.py.
- name: car_turn
  path: out/stress/car_turn
  camera: out/stress/car_turn/camera.yaml
  mode: mono
  align: sim3
- name: desk_plane
  path: out/stress/desk_plane
  camera: out/stress/desk_plane/camera.yaml
  mode: mono
  align: sim3
- name: highway
  path: out/stress/highway
  camera: out/stress/highway/camera.yaml
  mode: mono
  align: sim3
- name: walk_rotation
  path: out/stress/walk_rotation
  camera: out/stress/walk_rotation/camera.yaml
  mode: mono
  align: sim3
- name: shake
  path: out/stress/shake
  camera: out/stress/shake/camera.yaml
  mode: mono
  align: sim3
- name: room_loop
  path: out/stress/room_loop
  camera: out/stress/room_loop/camera.yaml
  mode: mono
  align: sim3
