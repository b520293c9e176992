"""Two-view model selection for monocular initialization: a plane (homography) or a general scene (essential matrix).

Both models are estimated robustly (pycolmap's LO-RANSAC) and then scored on every match with the same
truncated chi-square score, as the ORB-SLAM paper describes (Mur-Artal et al., 2015, section IV): a match adds
``GAMMA - e`` to a model's score when its error ``e`` (squared pixels over the keypoint's variance, summed over
both images) is under the model's threshold, nothing otherwise. The homography's error is the transfer error
in both directions (2 degrees of freedom, threshold ``CHI2_2DOF``); the essential matrix's is the distance to
the epipolar line in both images (1 degree of freedom, ``CHI2_1DOF``), with the same ``GAMMA`` so that the
scores compare. The homography wins when ``R_H = S_H / (S_H + S_E)`` exceeds ``HOMOGRAPHY_RATIO``: then the
scene is a plane (or the motion a rotation), for which the essential matrix is ill-defined and a fundamental
matrix, which has more freedom, fits better than either, so a test between F and E says nothing about whether
the camera is calibrated.

A homography decomposes into up to four (rotation, translation, plane normal) solutions; the caller
triangulates with each and keeps the one that explains the matches (see :mod:`vslam.slam.initializer`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from vslam.slam.geometry import CHI2_1DOF, CHI2_2DOF

GAMMA = CHI2_2DOF
"""Score of a match with no error, for both models."""

HOMOGRAPHY_RATIO = 0.45
"""The homography is chosen when its share of the two scores exceeds this (the value the ORB-SLAM paper gives)."""


@dataclass(frozen=True)
class TwoViewModel:
    """The model chosen for a pair of frames."""

    kind: str
    """``homography`` (a plane or a pure rotation) or ``essential`` (a general scene)."""
    poses: tuple[np.ndarray, ...]
    """``(4, 4)`` ``cam2_from_cam1`` candidates with unit translation: the essential matrix's one (decomposed
    with the cheirality test), or the homography's decompositions (up to four)."""
    inliers: np.ndarray
    """``(M,)`` bool over the matches: inliers of the chosen model by its score's threshold."""
    homography_share: float
    """``S_H / (S_H + S_E)``."""


def homography_score(h: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, sigma2: np.ndarray
                     ) -> tuple[float, np.ndarray]:
    """``(score, inliers (M,))`` of a homography ``x2 ~ h x1`` on pixel matches ``(M, 2)`` with variances
    ``sigma2`` ``(M,)`` pixels^2."""
    e21 = _transfer_error2(h, uv1, uv2) / sigma2
    e12 = _transfer_error2(np.linalg.inv(h), uv2, uv1) / sigma2
    ok21, ok12 = e21 < CHI2_2DOF, e12 < CHI2_2DOF
    score = np.where(ok21, GAMMA - e21, 0.0).sum() + np.where(ok12, GAMMA - e12, 0.0).sum()
    return float(score), ok21 & ok12


def epipolar_score(f: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, sigma2: np.ndarray
                   ) -> tuple[float, np.ndarray]:
    """``(score, inliers (M,))`` of a fundamental matrix ``x2^T f x1 = 0`` on pixel matches ``(M, 2)`` with
    variances ``sigma2`` ``(M,)`` pixels^2."""
    score, inliers = _epipolar(f[None], uv1, uv2, sigma2)
    return float(score[0]), inliers[0]


def epipolar_scores(f: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, sigma2: np.ndarray) -> np.ndarray:
    """:func:`epipolar_score` of fundamental matrices ``(D, 3, 3)`` at once: ``(D,)`` scores."""
    return _epipolar(f, uv1, uv2, sigma2)[0]


def _epipolar(f: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, sigma2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x1 = np.c_[uv1, np.ones(len(uv1))]
    x2 = np.c_[uv2, np.ones(len(uv2))]
    line2 = x1 @ f.transpose(0, 2, 1)  # epipolar lines in image 2, (D, M, 3)
    line1 = x2 @ f  # and in image 1
    num = (x2 * line2).sum(-1) ** 2
    d2 = num / np.maximum(line2[..., 0] ** 2 + line2[..., 1] ** 2, 1e-300) / sigma2
    d1 = num / np.maximum(line1[..., 0] ** 2 + line1[..., 1] ** 2, 1e-300) / sigma2
    ok2, ok1 = d2 < CHI2_1DOF, d1 < CHI2_1DOF
    score = np.where(ok2, GAMMA - d2, 0.0).sum(-1) + np.where(ok1, GAMMA - d1, 0.0).sum(-1)
    return score, ok1 & ok2


def homography_poses(h: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, ...]:  # noqa: N803
    """``cam2_from_cam1`` ``(4, 4)`` decompositions of a pixel homography ``h = K (R + t n^T / d) K^-1`` with
    unit translation; a (near) pure rotation gives its rotation with a zero translation."""
    _, rotations, translations, _ = cv2.decomposeHomographyMat(h, K)
    out = []
    for r, t in zip(rotations, translations, strict=True):
        pose = np.eye(4)
        pose[:3, :3] = r
        t = t.reshape(3)
        norm = float(np.linalg.norm(t))
        pose[:3, 3] = t / norm if norm > 1e-12 else 0.0
        out.append(pose)
    return tuple(out)


def select(uv1: np.ndarray, uv2: np.ndarray, sigma2: np.ndarray, camera: pycolmap.Camera, K: np.ndarray,  # noqa: N803
           options: pycolmap.RANSACOptions) -> TwoViewModel | None:
    """Estimate both models on pixel matches ``(M, 2)`` of an undistorted pinhole camera (``camera`` for
    pycolmap, ``K`` its ``(3, 3)`` matrix), score them, and return the chosen one (None when neither could be
    estimated)."""
    essential = pycolmap.estimate_essential_matrix(uv1, uv2, camera, camera, options)
    homography = pycolmap.estimate_homography_matrix(uv1, uv2, options)
    k_inv = np.linalg.inv(K)
    s_e, in_e = (0.0, np.zeros(len(uv1), bool)) if essential is None else epipolar_score(
        k_inv.T @ essential["E"] @ k_inv, uv1, uv2, sigma2)
    s_h, in_h = (0.0, np.zeros(len(uv1), bool)) if homography is None else homography_score(
        homography["H"], uv1, uv2, sigma2)
    if s_e + s_h <= 0.0:
        return None
    share = s_h / (s_e + s_h)
    if share > HOMOGRAPHY_RATIO and homography is not None:
        return TwoViewModel("homography", homography_poses(homography["H"], K), in_h, share)
    if essential is None:
        return None
    pose = np.eye(4)
    pose[:3] = essential["cam2_from_cam1"].matrix()
    norm = float(np.linalg.norm(pose[:3, 3]))
    if norm < 1e-12:
        return None
    pose[:3, 3] /= norm
    return TwoViewModel("essential", (pose,), in_e, share)


def _transfer_error2(h: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Squared pixel distance ``(M,)`` between ``dst`` and ``src`` mapped by ``h`` (infinite behind the plane at
    infinity)."""
    p = np.c_[src, np.ones(len(src))] @ h.T
    w = p[:, 2]
    safe = np.where(np.abs(w) > 1e-12, w, 1e-12)
    d = p[:, :2] / safe[:, None] - dst
    return np.where(np.abs(w) > 1e-12, (d * d).sum(1), np.inf)
