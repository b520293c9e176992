"""Runs of frames lost after tracking started, from a run's per-frame states (``summary.json``'s ``lost_runs`` and
``relocalization_frames_max``).

A *lost run* is a maximal stretch of consecutive frames fed to the tracker that were not tracked (state other than
``OK``: lost, or waiting for a new map to initialize), after the first tracked frame; frames before it (the
initialization, or relocalizing in a loaded map at the start) are not counted. A run *ended with tracking back*
when the frame after it was tracked, in the same map as the last frame before it where the frames' maps are known
(a run that ends in a new map is not a relocalization).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence


def lost_runs(tracked: Sequence[bool]) -> list[tuple[int, int]]:
    """``(first frame, length)`` of each run of untracked frames after the first tracked one; frames are
    positions in ``tracked`` (the order they were fed)."""
    runs: list[tuple[int, int]] = []
    started = False
    start: int | None = None
    for k, ok in enumerate(tracked):
        if ok:
            if start is not None:
                runs.append((start, k - start))
                start = None
            started = True
        elif started and start is None:
            start = k
    if start is not None:
        runs.append((start, len(tracked) - start))
    return runs


def relocalization_frames_max(runs: Sequence[tuple[int, int]], frames: int,
                              map_of: Mapping[int, int] | None = None) -> int | None:
    """The length of the longest of ``runs`` (from :func:`lost_runs` over ``frames`` frames) that ended with
    tracking back, or ``None`` when none did. ``map_of``: the map of each tracked frame, where known; a run whose
    next frame is in another map than the frame before it is not counted."""
    best: int | None = None
    for start, length in runs:
        after = start + length
        if after >= frames:
            continue  # still lost at the end
        if map_of is not None:
            before_map, after_map = map_of.get(start - 1), map_of.get(after)
            if before_map is not None and after_map is not None and before_map != after_map:
                continue
        best = length if best is None else max(best, length)
    return best
