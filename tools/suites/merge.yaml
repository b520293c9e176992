# Map merging suite of `vslam bench` (issue 11): the stress suite's room circled twice, uninterrupted and with
# frames 70-129 black (2 s, a third of the first round). The blackout is long enough that tracking stays lost for
# SlamConfig.new_map_after_s and a new map starts; the camera comes out of it facing walls the first map has not
# seen, so the new map grows on its own until the second round brings the camera back to where the first map
# started, and the first map is merged into it there (summary.json: maps 1, maps_merged 1).
# Generate the room first (python tools/make_stress_suite.py --out out/stress), then:
#   vslam bench tools/suites/merge.yaml --runs 3 --out out/bench_merge --table docs/benchmarks_merge.md
- name: room_loop
  path: out/stress/room_loop
  camera: out/stress/room_loop/camera.yaml
  mode: mono
  align: sim3
- name: room_loop_blackout_70_60       # frames 70..129 black: a new map, merged with the first on the revisit
  path: out/stress/room_loop
  camera: out/stress/room_loop/camera.yaml
  mode: mono
  align: sim3
  edit: {blackout: [70, 60]}
