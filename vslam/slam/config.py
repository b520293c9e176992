"""Settings of the SLAM pipeline as one frozen dataclass; nothing is read from the environment."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SlamConfig:
    """All tunable settings of a run. Defaults suit 640x480 at 30 Hz; :func:`for_image` scales the feature count."""

    n_features: int = 1000
    """ORB features kept per frame, spread over the image."""
    scale_factor: float = 1.2
    """Scale between pyramid levels."""
    n_levels: int = 8
    """Pyramid levels."""
    fast_threshold: int = 20
    """FAST score from which a corner is strong (exactly the corners a detection with this threshold finds);
    the grid prefers strong corners."""
    fast_threshold_min: int = 7
    """FAST threshold of the detection; corners scoring below ``fast_threshold`` only fill grid cells where the
    strong ones are too few."""
    grid_cell_px: int = 40
    """Cell size of the grid that spreads features over the image, pixels."""
    init_min_matches: int = 100
    """Fewest matches between the two initialization frames."""
    init_min_triangulated: int = 80
    """Fewest well-triangulated points for an accepted initialization."""
    init_min_parallax_deg: float = 1.0
    """Parallax that the ``init_parallax_rank``-th best-triangulated point must reach, degrees."""
    init_good_parallax_deg: float = 2.5
    """Parallax asked of that point while the two frames are less than ``init_patience_s`` apart: a short
    baseline over a shallow scene leaves the initial map distorted, so a little more motion is worth waiting
    for, but not long (fast forward motion loses the overlap)."""
    init_patience_s: float = 0.2
    """Time during which initialization waits for ``init_good_parallax_deg``, seconds."""
    init_parallax_rank: int = 50
    """Which point's parallax (counted from the largest) is tested; a median would wait for parallax on
    distant points, which forward motion (KITTI) gives late."""
    init_consensus_runs: int = 3
    """RANSAC runs of the two-view estimator, with seeds ``seed``, ``seed + 1``, ...: a pair is accepted only
    when all of them find the same relative pose. A short baseline leaves the essential matrix ill-conditioned
    (its twisted-pair and bas-relief solutions score alike), and such a pair's pose depends on the seed."""
    init_consensus_deg: float = 5.0
    """Largest rotation or translation-direction difference between the runs' poses, degrees."""
    init_max_frames_apart: int = 30
    """A new reference frame is taken when initialization has failed this many frames against the old one."""
    init_direction_min_angle_deg: float = 30.0
    """Translation directions at least this far from an essential matrix's are scored against it."""
    init_direction_margin: float = 0.0
    """Score per match (chi-square units over both images) by which an essential matrix's translation direction
    must beat every direction ``init_direction_min_angle_deg`` away; a smaller margin means the pair does not
    determine the direction (distant points only, or a wrong RANSAC optimum) and initialization waits
    (:mod:`vslam.slam.two_view_direction`)."""
    search_radius_px: float = 15.0
    """Search radius of the constant-velocity projection search at level 0, pixels."""
    local_map_radius_px: float = 4.0
    """Search radius of the local-map projection search at level 0, pixels (scaled by the level)."""
    match_threshold_high: int = 100
    """Largest Hamming distance of an accepted match."""
    match_threshold_low: int = 50
    """Hamming distance for strict searches (triangulation, initialization)."""
    ratio: float = 0.9
    """Best-to-second-best Hamming ratio for projection searches."""
    keyframe_match_ratio: float = 0.9
    """Ratio of the matching of a frame with a keyframe's keypoints when there is no pose to search around
    (relocalization, the reference-keyframe fallback): against every keypoint of the frame, followed by PnP
    RANSAC. On the TUM sample after a 10-frame blackout, 0.75 left 14-45 matches of the nearest keyframe's 315
    and PnP failed; 0.9 gave 71-112 matches and 30-63 PnP inliers."""
    min_tracked: int = 30
    """Fewest pose inliers for the frame to count as tracked."""
    covisible_keyframes: int = 10
    """Neighbour keyframes used for local mapping triangulation and fusion."""
    covisibility_min_weight: int = 15
    """Shared landmarks from which a covisibility edge is strong: local mapping takes its neighbours among the
    strong edges (the strongest edge when there is none)."""
    local_keyframes: int = 20
    """Keyframes of the local map used by tracking."""
    relocalization_candidates: int = 3
    """Keyframes a lost frame tries to relocalize against (descriptor matching and PnP each), the best ranked by
    shared landmark descriptors; bounds the cost of a lost frame."""
    relocalization_sample: int = 200
    """Keypoints of a lost frame whose descriptors rank the keyframes (against every landmark's)."""
    relocalization_keyframe_gap_s: float = 1.0
    """After a relocalization no keyframe is made for this long unless the frame is nearly lost (fewer than twice
    ``min_tracked`` inliers): a relocalized pose rests on one keyframe's matches, and tracking against the map
    settles it before the map is extended from it (ORB-SLAM waits a second too, without exception). A frame just
    relocalized tracks about as many landmarks as ``tracking_margin`` asks for before waiting for the mapper, so
    that margin would void the wait. teddy with frames 100-114 black: ATE 21.1 mm (``--sync``) making keyframes
    at once, 7.0 mm with the wait; asynchronous (bench, 3 runs) 13.5 mm [8.0-17.0], 14.2 [13.7-15.8] with the
    margin as the exception."""
    new_map_after_s: float = 1.0
    """Seconds of lost frames (relocalization failing) after which a new map is started; the old map is kept
    (``maps/<k>/`` in the output folder)."""
    keyframe_min_interval: int = 0
    """Frames after a keyframe before the next one may be inserted (0: a tenth of a second of frames)."""
    mapping_queue: int = 1
    """Keyframes that may be in the back end's mapping at once (their mapping jobs queued or running). With one,
    a new keyframe waits for the last one's mapping result, which leaves the worker idle between the two and
    thins the keyframes of a fast camera; with two the next one is queued behind it, and each mapping result
    queues its local bundle adjustment, which the next mapping job interrupts (:class:`LocalMapper`). Measured
    with two (``docs/profile.md``, 10 flat-out runs each): KITTI 07 made 70-76 keyframes instead of about 52,
    but its ATE stayed (0.378 m median against 0.382) and its frame p95 rose to 2.02x the median (1.84x);
    teddy's frame p95 fell to 1.56x (1.79x), its ATE 8.6 mm against 8.0."""
    keyframe_tracked_ratio: float = 0.9
    """A keyframe is due when the frame tracks fewer than this fraction of the reference keyframe's points."""
    keyframe_urgent_ratio: float = 0.5
    """A frame tracking fewer than this fraction of the landmarks the last keyframe was made with wants a
    keyframe (even a weak one). Half leaves the mapper a frame or two before the matches are gone when they fall
    by a third per frame (a car turning)."""
    tracking_margin: float = 2.0
    """A frame with fewer than this many times ``min_tracked`` matches is close to losing tracking: it waits for
    the keyframes being mapped (tracking must not outrun the map), and may make a keyframe though weak. (Waiting
    already under ``keyframe_urgent_ratio`` slowed teddy to 25-28 frames/s, against 30-34 without, and made
    neither the stress suite's car turn nor KITTI 07 more accurate, 3 seeds each.) A wait costs the tracking
    thread the rest of a mapping job, 20-45 ms on KITTI 07 fed flat out. With 3 (90 matches) those waits were
    most of its frames above the p95: frame p95 62-77 ms over 6 asynchronous runs, against 44-58 ms over 9 with
    2. The ATE was the same (0.36-0.39 m against 0.35-0.40 m), every frame was tracked, and teddy and the stress
    suite's car, highway, shake and walk scenarios were unchanged (``docs/profile.md``)."""
    weak_inliers: int = 60
    """A frame tracked with fewer pose inliers is weak: its pose is output, but the next frame is still
    predicted from the last strong frame (at most ``max_weak_frames`` in a row)."""
    max_weak_frames: int = 3
    """Weak frames in a row after which a weak frame is used like a strong one."""
    keyframe_min_inliers: int = 40
    """No keyframe is made from a frame tracked with fewer pose inliers (blurred frames give poor keyframes),
    except from a frame that follows ``max_weak_frames`` weak frames: there the matches are dwindling, and a
    keyframe with ``min_tracked`` inliers is better than losing tracking."""
    keyframe_redundancy: float = 0.9
    """A keyframe is culled when more than this fraction of its landmarks is seen by three other keyframes."""
    keyframe_cull_age: int = 10
    """The newest keyframes, this many, are never culled as redundant."""
    keyframe_min_observations: int = 30
    """A keyframe left with fewer landmark observations after bundle adjustment is removed (its pose is
    no longer supported by the map)."""
    vocabulary: str | None = None
    """Vocabulary file (our ``.npz`` or ORB-SLAM's DBoW2 ``ORBvoc.txt``); ``None``: the one shipped with vslam
    (:func:`vslam.bow.default_vocabulary`); ``""``: none (triangulation then tries every pair near the epipolar
    line, about 3x slower)."""
    bow_direct_level: int = 2
    """Depth of the vocabulary nodes that group features for triangulation (the direct index; ORB-SLAM's
    ``levelsup`` 4 of a depth-6 tree)."""
    loop_closure: bool = True
    """Detect revisited places and correct the map by them (``vslam run --no-loop-closure`` turns it off); needs
    a vocabulary."""
    loop_max_rotation_deg: float = 30.0
    """Largest rotation a loop may correct the current keyframe by, degrees. A loop corrects drift, and the
    rotation drift of visual SLAM stays within a few degrees even over kilometres; a larger "correction" comes
    from a place that merely looks the same (repeated textures, posters, tiles) and is rejected."""
    loop_ba_iterations: int = 10
    """Iterations of the global bundle adjustment queued after a loop correction (0: none; it stops early for a
    new keyframe's mapping, as local bundle adjustment does, and the final refinement runs anyway)."""
    loop_consistency: int = 3
    """Consecutive keyframes whose loop candidates must agree (overlapping covisibility groups) before one is
    verified geometrically."""
    ba_keyframes: int = 20
    """Covisible keyframes optimized with a new keyframe in local bundle adjustment (the rest are fixed)."""
    ba_iterations: int = 10
    """Levenberg-Marquardt iterations of local bundle adjustment (after the outlier pass)."""
    ba_solver: str = "schur"
    """Bundle-adjustment solver: ``schur`` (numpy Levenberg-Marquardt with a Schur complement, about 3.5x faster
    on local problems, docs/benchmarks_bundle.md), ``gtsam`` (the reference; same cost and stopping rule) or
    ``ceres`` (pycolmap's Ceres, :mod:`vslam.slam.bundle_colmap`; global problems: docs/benchmarks_global_ba.md)."""
    final_ba_iterations: int = 20
    """Iterations of the global bundle adjustment at the end of a run (0 disables it)."""
    refine_intrinsics: bool = True
    """Monocular: the final bundle adjustment also refines the camera's focal length and two radial distortion terms
    when the map's observations ask for it (a likelihood-ratio test; :mod:`vslam.slam.self_calibration`), and the
    map and every frame then take the refined camera (``summary.json``'s ``intrinsics``). KITTI 07's calibration
    bias drifted the map's scale by 25 % over its first turn."""
    refine_camera_field: bool = True
    """With :attr:`refine_intrinsics`, once the radial refinement was accepted: then also a smooth correction field
    of the camera (polynomial, degrees 2-4), taken when it predicts held-out landmarks better than the radial terms
    alone (:mod:`vslam.slam.camera_field`; ``summary.json``'s ``camera_field``). On two recorded KITTI 07 maps it
    took the early part's error from 0.09 to 0.06-0.07 m."""
    refine_keypoints_mb: float = 1024.0
    """Memory the frame records may hold for the final refinement's re-matching of every frame against the final
    map (:class:`vslam.slam.records.FrameKeypoints`: 41 bytes a keypoint, 41 kB a frame of 1000; 0 turns the
    re-matching off). Frames past it are refined on their own matches only."""
    sensor: str = "mono"
    """``mono``, ``rgbd`` or ``stereo``: with ``rgbd`` and ``stereo`` frames carry keypoint depths (from a
    registered depth image, :mod:`vslam.slam.depth`, or from matching the right image of a rectified pair,
    :mod:`vslam.slam.stereo`), the map starts from one frame, close keypoints make landmarks at once, and pose
    optimization and bundle adjustment add the right coordinate of each observation with depth."""
    close_depth_baselines: float = 40.0
    """RGB-D and stereo: a keypoint closer than this many baselines (``Camera.stereo_baseline``, else
    ``Camera.rgbd_baseline``) is close (ORB-SLAM's ``ThDepth``): close keypoints make landmarks from one keyframe,
    far ones only by triangulation."""
    stereo_match_threshold: int = 75
    """Stereo: largest Hamming distance of a left-right match (between ``match_threshold_low`` and
    ``match_threshold_high``, as ORB-SLAM2's stereo matching)."""
    stereo_row_band_px: float = 2.0
    """Stereo: a right keypoint is a candidate for the left keypoints within this many rows of its own, times its
    pyramid scale (rectified rows agree to the keypoint's localization error)."""
    stereo_min_depth_baselines: float = 1.0
    """Stereo: nearest depth matched, in baselines: the largest disparity searched is ``fx /`` this."""
    stereo_sad_radius: int = 5
    """Stereo: half side of the square patch compared by SAD in the sub-pixel refinement, pixels of the
    keypoint's pyramid level (11 x 11)."""
    stereo_sad_search: int = 5
    """Stereo: the refinement slides the right patch this many level pixels either way along the row."""
    stereo_sad_outlier_factor: float = 2.1
    """Stereo: a match whose best SAD exceeds this many times the frame's median is dropped (ORB-SLAM2's
    ``1.5 * 1.4`` robust threshold)."""
    rgbd_init_min_points: int = 300
    """RGB-D: fewest keypoints with depth for a frame to start the map."""
    rgbd_min_new_points: int = 100
    """RGB-D: a new keyframe makes landmarks of its unmatched keypoints nearest first, all close ones and at
    least this many counting matched ones (ORB-SLAM's 100), far ones included when the close ones are too few."""
    seed: int = 0
    """Seed of every random choice (RANSAC); the same seed and input give the same result in synchronous mode."""

    @property
    def has_depth(self) -> bool:
        """Whether keypoints carry a depth (RGB-D or stereo): a metric map started from one frame."""
        return self.sensor in ("rgbd", "stereo")

    @staticmethod
    def for_image(width: int, height: int, **overrides: object) -> SlamConfig:
        """Defaults for an image size: 1000 features up to about 0.4 MP, 2000 above (KITTI)."""
        n = 2000 if width * height > 400_000 else 1000
        values: dict[str, object] = {"n_features": n}
        values.update(overrides)
        return SlamConfig(**values)  # type: ignore[arg-type]
