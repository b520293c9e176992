"""Seeded camera trajectories of the stress scenarios, as continuous functions of time.

A :class:`PoseTrack` samples a trajectory densely (50 samples per frame interval) and interpolates between the
samples, so every time has one exact pose: the ground truth of frame ``i`` is ``world_from_cam(t_i)`` and the
sub-frame poses of motion blur come from the same function.

World frame: z up, metres (x, y horizontal). The camera is carried by a *body* with x forward, y left, z up,
oriented by yaw (about z, from x towards y), pitch (positive looks down) and roll; the camera frame is OpenCV's
(x right, y down, z forward along the body's x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: camera axes in the body frame: columns are the camera's x (right), y (down), z (forward)
BODY_FROM_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
#: dense samples per frame interval
OVERSAMPLE = 50


def body_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """``world_from_body`` rotation ``(3, 3)``: ``Rz(yaw) Ry(pitch) Rx(roll)``, radians."""
    cy, sy, cp, sp, cr, sr = (
        math.cos(yaw),
        math.sin(yaw),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(roll),
        math.sin(roll),
    )
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class PoseTrack:
    """A camera trajectory sampled densely in time (see the module docstring)."""

    times: np.ndarray
    """``(M,)`` seconds, increasing."""
    positions: np.ndarray
    """``(M, 3)`` camera centre in the world frame, metres."""
    angles: np.ndarray
    """``(M, 3)`` body yaw, pitch, roll in radians (unwrapped: continuous)."""

    def world_from_cam(self, t: float) -> np.ndarray:
        """The ``(4, 4)`` ``world_from_cam`` pose at time ``t`` (linear interpolation of the samples)."""
        p = np.array([np.interp(t, self.times, self.positions[:, i]) for i in range(3)])
        a = [float(np.interp(t, self.times, self.angles[:, i])) for i in range(3)]
        pose = np.eye(4)
        pose[:3, :3] = body_rotation(*a) @ BODY_FROM_CAM
        pose[:3, 3] = p
        return pose


@dataclass(frozen=True)
class Motion:
    """A scenario's trajectory and the frame ranges of the motions it claims."""

    track: PoseTrack
    """The continuous trajectory."""
    segments: dict[str, tuple[int, int]]
    """Named frame ranges ``[first, last)`` (``"turn"``, ``"rotation"``, ``"shake"``, ...)."""


def smoothstep(x: np.ndarray) -> np.ndarray:
    """C2 step from 0 (x <= 0) to 1 (x >= 1): ``6x^5 - 15x^4 + 10x^3``."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


def ramp(t: np.ndarray, t0: float, t1: float, a: float, b: float) -> np.ndarray:
    """``a`` before ``t0``, ``b`` after ``t1``, a smooth step between."""
    return a + (b - a) * smoothstep((t - t0) / (t1 - t0))


def plateau(t: np.ndarray, t0: float, t1: float, rise: float) -> np.ndarray:
    """1 on ``[t0, t1]``, 0 before ``t0 - rise`` and after ``t1 + rise``, smooth in between."""
    return smoothstep((t - (t0 - rise)) / rise) * (1.0 - smoothstep((t - t1) / rise))


def cumulative(t: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Cumulative trapezoid integral ``(M,)`` of samples ``f (M,)`` over ``t (M,)``, starting at 0."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(t))])


def time_grid(frames: int, fps: float) -> np.ndarray:
    """Dense times ``(M,)`` from 0 to one frame past the last frame (room for blur sub-frames)."""
    return np.linspace(0.0, frames / fps, frames * OVERSAMPLE + 1)


def planar(t: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray, yaw0: float = 0.0) -> tuple[np.ndarray, ...]:
    """Integrate a planar motion: positions ``x, y (M,)``, yaw ``(M,)`` and distance ``(M,)`` from speed (m/s)
    and yaw rate (rad/s) samples ``(M,)``, starting at the origin with heading ``yaw0``."""
    yaw = yaw0 + cumulative(t, yaw_rate)
    x = cumulative(t, speed * np.cos(yaw))
    y = cumulative(t, speed * np.sin(yaw))
    return x, y, yaw, cumulative(t, speed)


def along_curve(curve: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Points ``(M, D)`` at arc lengths ``distance (M,)`` along a densely sampled polyline ``curve (K, D)``."""
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    length = np.concatenate([[0.0], np.cumsum(seg)])
    if distance.max() > length[-1]:
        raise ValueError("the curve is shorter than the distance travelled")
    return np.stack([np.interp(distance, length, curve[:, i]) for i in range(curve.shape[1])], axis=1)


def walk_bob(distance: np.ndarray, gait: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Head motion of a walk: height, pitch and roll offsets ``(M,)`` (metres, radians) as functions of the
    distance walked, scaled by ``gait (M,)`` (1 walking, 0 standing: then there is none at all)."""
    step = rng.uniform(0.65, 0.75)
    phase = rng.uniform(0, 2 * math.pi, 3)
    z = 0.012 * np.sin(2 * math.pi * distance / step + phase[0]) * gait
    pitch = math.radians(0.6) * np.sin(2 * math.pi * distance / step + phase[1]) * gait
    roll = math.radians(0.5) * np.sin(math.pi * distance / step + phase[2]) * gait
    return z, pitch, roll


def vibration(t: np.ndarray, rng: np.random.Generator, degrees: float) -> np.ndarray:
    """A small smooth oscillation ``(M,)`` in radians (two incommensurate sines), amplitude ~``degrees``."""
    f = rng.uniform(0.8, 1.6), rng.uniform(2.5, 3.5)
    p = rng.uniform(0, 2 * math.pi, 2)
    return math.radians(degrees) * (
        0.7 * np.sin(2 * math.pi * f[0] * t + p[0]) + 0.3 * np.sin(2 * math.pi * f[1] * t + p[1])
    )


def _track(t: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, yaw, pitch, roll) -> PoseTrack:
    """Assemble a :class:`PoseTrack` (angles broadcast to the time grid)."""
    ones = np.ones_like(t)
    angles = np.stack([yaw * ones, pitch * ones, roll * ones], axis=1)
    return PoseTrack(t, np.stack([x, y, z], axis=1), angles)


# ------------------------------------------------------------------------------------------- scenarios


def car_turn(rng: np.random.Generator, frames: int, fps: float) -> Motion:
    """Straight at ~6 m/s, slow to ~4.5, a left turn of exactly 90 degrees with a plateau of 3.3-3.8 degrees per
    frame, then accelerate to 8 m/s and cruise. Camera 1.65 m high, looking ahead, small vibrations."""
    t = time_grid(frames, fps)
    rate = rng.uniform(3.3, 3.8)  # degrees per frame at the plateau
    rise = 5.0  # frames
    hold = 90.0 / rate - rise
    f_turn = 0.28 * frames
    turn = (f_turn, f_turn + 2 * rise + hold)
    v0, v_turn = rng.uniform(5.5, 6.5), rng.uniform(4.2, 4.8)
    speed = ramp(t, (f_turn - 15) / fps, (f_turn - 2) / fps, v0, v_turn)
    accel = (turn[1] + 5, turn[1] + 55)
    speed = np.where(t > accel[0] / fps, ramp(t, accel[0] / fps, accel[1] / fps, v_turn, 8.0), speed)
    w = math.radians(rate) * fps
    yaw_rate = (
        w * smoothstep((t - f_turn / fps) * fps / rise) * (1 - smoothstep((t - (turn[1] - rise) / fps) * fps / rise))
    )
    x, y, yaw, _ = planar(t, speed, yaw_rate)
    z = 1.65 + 0.004 * np.sin(2 * math.pi * rng.uniform(1, 2) * t)
    track = _track(t, x, y, z, yaw, math.radians(1.0) + vibration(t, rng, 0.25), vibration(t, rng, 0.2))
    seg = {"turn": (int(turn[0]), int(math.ceil(turn[1]))), "accelerate": (int(accel[0]), int(accel[1]))}
    return Motion(track, seg)


def highway(rng: np.random.Generator, frames: int, fps: float) -> Motion:
    """25 m/s along +x with a gentle lane sway (heading within ~0.5 degree), camera 1.6 m high."""
    t = time_grid(frames, fps)
    sway = math.radians(0.5) * 2 * math.pi / 6.0 * np.cos(2 * math.pi * t / 6.0 + rng.uniform(0, 6.28))
    x, y, yaw, _ = planar(t, np.full_like(t, 25.0), sway, 0.0)
    z = 1.6 + 0.006 * np.sin(2 * math.pi * rng.uniform(1.5, 2.5) * t)
    track = _track(t, x, y, z, yaw, math.radians(0.5) + vibration(t, rng, 0.15), vibration(t, rng, 0.15))
    return Motion(track, {"cruise": (0, frames)})


def desk(rng: np.random.Generator, frames: int, fps: float) -> Motion:
    """A hand-held camera 0.4-0.5 m over a desk (the plane z = 0), looking down 65-80 degrees, moving 1.1-1.9 cm
    per frame around a drifting ellipse, yawing slowly (+-25 degrees)."""
    t = time_grid(frames, fps)
    phi = np.linspace(0.0, 40 * math.pi, 40000)
    p = rng.uniform(0, 2 * math.pi, 4)
    # an ellipse whose centre drifts slowly: no sharp turns (the chord of a frame stays ~ its arc)
    drift = np.stack([0.05 * np.sin(0.31 * phi + p[1]), 0.04 * np.cos(0.23 * phi + p[1])], axis=1)
    curve = np.stack([0.25 * np.cos(phi + p[0]), 0.15 * np.sin(phi + p[0])], axis=1) + drift
    speed = 0.45 * (1 + 0.25 * np.sin(2 * math.pi * t / 4.0 + p[2]))
    xy = along_curve(curve, cumulative(t, speed))
    z = 0.45 + 0.04 * np.sin(2 * math.pi * t / 6.0 + p[3])
    yaw = math.radians(rng.uniform(-20, 20)) + math.radians(25) * np.sin(2 * math.pi * t / 9.0)
    pitch = math.radians(72) + math.radians(6) * np.sin(2 * math.pi * t / 7.0)
    roll = math.radians(3) * np.sin(2 * math.pi * t / 5.0)
    return Motion(_track(t, xy[:, 0], xy[:, 1], z, yaw, pitch, roll), {"handheld": (0, frames)})


def _walk(
    rng: np.random.Generator,
    t: np.ndarray,
    gait: np.ndarray,
    extra_yaw_rate: np.ndarray,
    start: tuple[float, float, float],
) -> tuple[np.ndarray, ...]:
    """A walk at ~1.3 m/s times ``gait (M,)``, wandering gently (yaw rate scaled by the gait too), plus
    ``extra_yaw_rate (M,)`` rad/s; from ``start = (x, y, yaw)``. Returns x, y, z, yaw, pitch, roll ``(M,)``."""
    v = rng.uniform(1.2, 1.4)
    wander = math.radians(8) * np.sin(2 * math.pi * t / rng.uniform(5, 7) + rng.uniform(0, 6.28))
    x, y, yaw, dist = planar(t, v * gait, wander * gait + extra_yaw_rate, start[2])
    bz, bp, br = walk_bob(dist, gait, rng)
    return x + start[0], y + start[1], 1.55 + bz, yaw, math.radians(4) + bp, br


def walk_rotation(rng: np.random.Generator, frames: int, fps: float) -> Motion:
    """Walk, stop, turn on the spot (yaw 40-50 degrees about the fixed camera centre), walk on."""
    t = time_grid(frames, fps)
    f = np.array([0.375, 0.4375, 0.625, 0.6875]) * frames  # stop starts, stopped, turn done, walking again
    gait = ramp(t, f[0] / fps, f[1] / fps, 1.0, 0.0) + ramp(t, f[2] / fps, f[3] / fps, 0.0, 1.0)
    angle = math.radians(rng.uniform(40, 50))
    yaw_turn = angle * smoothstep((t - f[1] / fps) / ((f[2] - f[1]) / fps))
    turn_rate = np.gradient(yaw_turn, t)  # zero wherever the gait is not (the turn happens standing)
    x, y, z, yaw, pitch, roll = _walk(rng, t, gait, turn_rate, (-6.0, -4.0, math.radians(30)))
    track = _track(t, x, y, z, yaw, pitch, roll)
    return Motion(track, {"rotation": (int(math.ceil(f[1])), int(f[2]) + 1)})


def shake(rng: np.random.Generator, frames: int, fps: float) -> Motion:
    """Walk with a fast shake: over 10 frames the camera moves 3x as far per frame and rotates in a fast
    oscillation (6 Hz, ~3x the walk's rotation per frame)."""
    t = time_grid(frames, fps)
    f0 = frames // 2
    w = plateau(t, f0 / fps, (f0 + 10) / fps, 1.0 / fps)
    x, y, z, yaw, pitch, roll = _walk(rng, t, 1.0 + 2.0 * w, np.zeros_like(t), (-6.0, -4.0, math.radians(30)))
    amp = math.radians(0.9)
    yaw = yaw + amp * w * np.sin(2 * math.pi * 6.0 * t)
    pitch = pitch + amp * w * np.sin(2 * math.pi * 6.0 * t + 1.3)
    return Motion(_track(t, x, y, z, yaw, pitch, roll), {"shake": (f0, f0 + 10)})


def room_loop(rng: np.random.Generator, frames: int, fps: float) -> Motion:
    """Two loops (720 degrees plus a little overlap) on a near-circle of radius ~1.35 m around the room's
    centre, looking forward and 35 degrees outward, walking; the second loop runs a few cm beside the first."""
    t = time_grid(frames, fps)
    end = 4 * math.pi + 0.3
    phi = np.linspace(0.0, end + 0.2, 40000)
    p = rng.uniform(0, 2 * math.pi)
    radius = 1.35 + 0.08 * np.sin(phi / 2 + p) + 0.05 * np.sin(3 * phi)
    curve = np.stack([radius * np.cos(phi), radius * np.sin(phi), phi], axis=1)
    length = float(np.sum(np.linalg.norm(np.diff(curve[:, :2], axis=0), axis=1) * (phi[1:] <= end)))
    v = length / ((frames - 1) / fps)
    dist = cumulative(t, np.full_like(t, v))
    seg = np.linalg.norm(np.diff(curve[:, :2], axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    pts = np.stack([np.interp(dist, arc, curve[:, i]) for i in range(3)], axis=1)
    bz, bp, br = walk_bob(dist, np.ones_like(t), rng)
    yaw = pts[:, 2] + math.radians(90 - 35)
    track = _track(t, pts[:, 0], pts[:, 1], 1.5 + bz, yaw, math.radians(5) + bp, br)
    return Motion(track, {"loops": (0, frames)})
