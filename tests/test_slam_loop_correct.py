"""Loop correction on the owner's map (``LoopCloser._correct``), on an exact synthetic map: the keyframes made while
the loop's verification was in the worker move with the current keyframe, so that every keyframe still sees its
landmarks where it observed them."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.loop_closer import LoopCloser
from vslam.slam.loop_closing import LoopOutcome
from vslam.slam.map import Map
from vslam.slam.sim3 import invert_similarity
from vslam.transforms import invert_pose, make_pose, make_similarity, so3_exp

ROOT = Path(__file__).resolve().parents[1]
N_POINTS = 60


def _normalized(m: Map, kf_id: int) -> np.ndarray:
    """``(P, 2)`` the keyframe's landmarks projected on its normalized image plane (scale-free)."""
    kf = m.keyframes[kf_id]
    x = m.positions[kf.point_ids[kf.point_ids >= 0]] @ kf.cam_from_world[:3, :3].T + kf.cam_from_world[:3, 3]
    return x[:, :2] / x[:, 2:]


class _Jobs:
    """The back end's submit, keeping the jobs (the essential graph queued by the correction)."""

    def __init__(self) -> None:
        self.jobs: list[object] = []

    def submit(self, job: object) -> None:
        self.jobs.append(job)


def test_keyframes_made_during_the_loop_check_move_with_the_current_one() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform([-2.0, -2.0, 4.0], [2.0, 2.0, 8.0], (N_POINTS, 3))
    m = Map(1.2, 8, covisibility_min_weight=2)
    for i in range(4):  # 0: the loop's keyframe; 1: the current one's neighbour; 2: current; 3: made meanwhile
        pose = make_pose(so3_exp(np.array([0.0, 0.02 * i, 0.0])), np.array([-0.3 * i, 0.0, 0.0]))
        x = points @ pose[:3, :3].T + pose[:3, 3]
        uv = 400.0 * x[:, :2] / x[:, 2:] + 320.0
        features = Features(uv, uv.copy(), np.zeros(N_POINTS, np.int64), np.zeros(N_POINTS, np.float32),
                            rng.integers(0, 256, (N_POINTS, 32), dtype=np.uint8))
        m.insert_keyframe(10 * i, float(i), features, pose, np.full(N_POINTS, -1, np.int64))
    # landmarks 0-19 seen by the loop's keyframe; 20-39 made by keyframe 1 and 40-59 by keyframe 3 (fused into
    # keyframe 2's view), both seen by keyframes 1-3
    for rows, first, seen_by in ((range(0, 20), 0, (0,)), (range(20, 40), 1, (1, 2, 3)), (range(40, 60), 3, (1, 2, 3))):
        rows = np.array(list(rows))
        ids = m.add_landmarks(points[rows], m.keyframes[first].features.descriptors[rows], first)
        for k in seen_by:
            m.add_observations(k, ids, rows)
    before = {k: _normalized(m, k) for k in m.keyframes}
    old_2, old_3 = m.keyframes[2].cam_from_world.copy(), m.keyframes[3].cam_from_world.copy()

    # the loop says the current keyframe's world drifted by a similarity (scale 1.2, 5 degrees, 0.4 m)
    new_from_old = make_similarity(1.2, so3_exp(np.array([0.0, 0.0, 0.09])), np.array([0.4, 0.0, -0.1]))
    cur_from_loop = old_2 @ invert_similarity(new_from_old) @ invert_pose(m.keyframes[0].cam_from_world)
    outcome = LoopOutcome(2, 0, cur_from_loop, 40, 40, np.zeros((0, 4), np.int64), ())
    closer = LoopCloser(Camera.load(ROOT / "calib" / "tum_fr3.yaml"), SlamConfig(), m, _Jobs(),  # type: ignore[arg-type]
                        fuse=lambda ops: np.zeros(0, np.int64), view=None, table=None,  # type: ignore[arg-type]
                        global_problem=lambda iterations: None)
    closer._correct(SimpleNamespace(connected=(1,)), outcome)  # type: ignore[arg-type] # the job knew 0-2 only

    for k in m.keyframes:
        np.testing.assert_allclose(_normalized(m, k), before[k], atol=1e-9, err_msg=f"keyframe {k}")
    # keyframe 3 kept its pose relative to the current keyframe (up to the correction's scale)
    rel_old = old_3 @ invert_pose(old_2)
    rel_new = m.keyframes[3].cam_from_world @ invert_pose(m.keyframes[2].cam_from_world)
    np.testing.assert_allclose(rel_new[:3, :3], rel_old[:3, :3], atol=1e-9)
    np.testing.assert_allclose(rel_new[:3, 3], 1.2 * rel_old[:3, 3], atol=1e-9)  # distances grow with the world
    assert closer.loops_closed == 1
