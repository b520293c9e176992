"""The grid distribution of ORB keypoints against a plain per-keypoint reference of the same rule."""

from __future__ import annotations

import cv2
import numpy as np

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import OrbExtractor


def _reference(extractor: OrbExtractor, strong: list[cv2.KeyPoint], weak: list[cv2.KeyPoint]) -> list[int]:
    """Indices into strong + weak, chosen one keypoint at a time as the rule says."""
    cfg, cam = extractor.config, extractor.camera
    kps = strong + weak
    out: list[int] = []
    for lv in sorted({k.octave for k in kps}):
        budget = int(extractor._level_budget[lv])
        cell = cfg.grid_cell_px * cfg.scale_factor**lv
        ncx, ncy = max(1, int(np.ceil(cam.width / cell))), max(1, int(np.ceil(cam.height / cell)))
        per_cell = max(1, int(np.ceil(budget / (ncx * ncy))))
        mine = [i for i in range(len(kps)) if kps[i].octave == lv]
        strong_here = sorted((i for i in mine if i < len(strong)), key=lambda i: -kps[i].response)
        taken_keys = {(int(kps[i].pt[0] * 4), int(kps[i].pt[1] * 4)) for i in strong_here}
        weak_here = sorted((i for i in mine if i >= len(strong)), key=lambda i: -kps[i].response)
        weak_here = [i for i in weak_here if (int(kps[i].pt[0] * 4), int(kps[i].pt[1] * 4)) not in taken_keys]
        counts: dict[int, int] = {}
        picked, spare = [], []
        for i in strong_here + weak_here:
            x, y = kps[i].pt
            c = min(int(y / cell), ncy - 1) * ncx + min(int(x / cell), ncx - 1)
            if counts.get(c, 0) < per_cell:
                counts[c] = counts.get(c, 0) + 1
                picked.append(i)
            elif i < len(strong):
                spare.append(i)
        if len(picked) > budget:
            picked = sorted(picked, key=lambda i: -kps[i].response)[:budget]
        out += picked + spare[: max(0, budget - len(picked))]
    return out


def test_distribution_follows_the_rule() -> None:
    rng = np.random.default_rng(4)
    camera = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
    extractor = OrbExtractor(camera, SlamConfig(n_features=300, n_levels=3))
    for trial in range(5):
        def keypoints(n: int, dense: bool) -> list[cv2.KeyPoint]:
            # clustered corners (some cells crowded, some empty) with repeated responses
            centre = rng.uniform([0, 0], [640, 480], (4, 2))
            xy = centre[rng.integers(0, 4, n)] + rng.normal(0, 60 if dense else 150, (n, 2))
            xy = np.clip(xy, 0, [639.9, 479.9]).astype(np.float32)
            resp = rng.choice(np.linspace(1e-4, 1e-2, 40), n)
            return [cv2.KeyPoint(float(x), float(y), 31, -1, float(r), int(o))
                    for (x, y), r, o in zip(xy, resp, rng.integers(0, 3, n), strict=True)]
        strong = keypoints(400, dense=True)
        weak = keypoints(500, dense=False) + [cv2.KeyPoint(k.pt[0], k.pt[1], 31, -1, k.response * 0.5, k.octave)
                                              for k in strong[:50]]  # the weak pass finds strong corners again
        got = extractor._distribute(strong, weak)
        kps = strong + weak
        want = [kps[i] for i in _reference(extractor, strong, weak)]
        assert [(k.pt, k.octave, k.response) for k in got] == [(k.pt, k.octave, k.response) for k in want], trial
        for lv in range(3):
            assert sum(1 for k in got if k.octave == lv) <= extractor._level_budget[lv]
