"""Head sway and coil trajectories as pure functions of time (numpy only).

Every pose is a function of the time alone, never of the previous frame, so any frame
can be produced on its own (random access for a live demo) and the motion does not
depend on the order frames are asked for. Randomness is drawn once, at construction.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from navapp.geometry import make_T, so3_exp

Array = np.ndarray
# direction in the head frame -> (surface point, unit outward normal), both head frame
SurfaceFn = Callable[[Array], tuple[Array, Array]]


@dataclass(frozen=True)
class Sinusoids:
    """A 3-vector signal: a sum of sinusoids per axis. Shapes (k, 3) for k terms."""

    amplitude: Array
    freq_hz: Array
    phase_rad: Array

    def __call__(self, t: float) -> Array:
        return np.sum(self.amplitude * np.sin(2 * np.pi * self.freq_hz * t + self.phase_rad), 0)

    @classmethod
    def random(cls, rng: np.random.Generator, peak: float, freqs_hz: Sequence[float]) -> Sinusoids:
        """Terms whose amplitudes add up to ``peak`` per axis, so ``peak`` bounds the signal."""
        k = len(freqs_hz)
        weights = rng.dirichlet(np.ones(k), size=3).T  # (k, 3), columns sum to 1
        freq = np.asarray(freqs_hz, float)[:, None] * rng.uniform(0.8, 1.25, (k, 3))
        phase = rng.uniform(0, 2 * np.pi, (k, 3))
        return cls(peak * weights, freq, phase)


@dataclass(frozen=True)
class HeadSway:
    """Slow head motion: rotation about a pivot in the neck plus a drift of the whole head."""

    rotation_rad: Sinusoids  # rotation vector, resting-head frame
    translation_m: Sinusoids
    pivot_head: Array  # (3,)

    def T_rest_head(self, t: float) -> Array:
        R = so3_exp(self.rotation_rad(t))
        p = self.pivot_head
        return make_T(R, self.translation_m(t) + p - R @ p)

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        rotation_deg: float,
        translation_m: float,
        freq_scale: float,
        pivot_head: Sequence[float],
    ) -> HeadSway:
        freqs = np.array([0.07, 0.17, 0.31]) * freq_scale
        return cls(
            Sinusoids.random(rng, np.radians(rotation_deg), freqs),
            Sinusoids.random(rng, translation_m, freqs * 0.8),
            np.asarray(pivot_head, float),
        )


def unit(v: Array) -> Array:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def slerp_unit(a: Array, b: Array, s: float) -> Array:
    """Spherical interpolation between unit vectors (falls back to a lerp when parallel)."""
    c = float(np.clip(np.dot(a, b), -1.0, 1.0))
    theta = np.arccos(c)
    if theta < 1e-6:
        return unit(a + s * (b - a))
    if np.pi - theta < 1e-6:
        raise ValueError("cannot interpolate between opposite directions")
    return (np.sin((1 - s) * theta) * a + np.sin(s * theta) * b) / np.sin(theta)


def smootherstep(s: float) -> float:
    """0 -> 1 with zero velocity and acceleration at both ends (a hand starts and stops)."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (s * (6 * s - 15) + 10)


def T_head_coil_on_surface(
    point_head: Array, normal_head: Array, handle_head: Array, lift_m: float = 0.0
) -> Array:
    """Coil pose touching the surface: +z into the head along -normal, +x along the handle.

    ``handle_head`` is the handle's direction seen from above (the head's axial plane,
    how "45 deg to the midline" is meant); the handle itself lies in the tangent plane.
    Where the surface is too steep for that (the sides of the head) the direction is
    projected onto the tangent plane instead.
    """
    z = -unit(normal_head)
    h = np.asarray(handle_head, float).copy()
    h[2] = 0.0
    if abs(z[2]) > 0.3:
        x = h - (np.dot(h, z) / z[2]) * np.array([0.0, 0.0, 1.0])  # lift vertically into the plane
    else:
        x = h - np.dot(h, z) * z
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("handle direction is parallel to the surface normal")
    x = unit(x)
    y = np.cross(z, x)
    return make_T(np.column_stack([x, y, z]), np.asarray(point_head) - lift_m * z)


@dataclass(frozen=True)
class CoilTarget:
    name: str
    direction_head: Array  # (3,) unit
    handle_head: Array  # (3,) unit


@dataclass(frozen=True)
class Segment:
    """Coil on ``src`` (a dwell when ``src == dst``) or moving to ``dst``, frames [start, stop)."""

    start: float
    stop: float
    src: int
    dst: int


class CoilTrajectory:
    """The coil held on scalp targets: dwell, lift, glide above the scalp, land, dwell.

    Segments are generated lazily but strictly in order from one seeded generator, so
    the schedule is the same whichever frames are asked for first.
    """

    def __init__(
        self,
        targets: Sequence[CoilTarget],
        surface: SurfaceFn,
        rng: np.random.Generator,
        *,
        fps: float,
        dwell_frames: tuple[int, int],
        move_frames: tuple[int, int],
        first_dwell_frames: int,
        lift_m: float,
        tremor_m: float,
        tremor_deg: float,
        static: bool = False,
    ):
        if not targets:
            raise ValueError("the coil needs at least one target")
        self.targets = list(targets)
        self.surface = surface
        self.fps = fps
        self.static = static or len(self.targets) == 1
        self.lift_m = lift_m
        self._rng = rng
        self._dwell = dwell_frames
        self._move = move_frames
        self._segments = [Segment(0.0, float(first_dwell_frames), 0, 0)]
        tremor_freqs = [0.23, 0.61]
        self._tremor_xy = Sinusoids.random(rng, tremor_m, tremor_freqs)
        self._tremor_yaw = Sinusoids.random(rng, np.radians(tremor_deg), tremor_freqs)
        self._rest = [self._on_target(i) for i in range(len(self.targets))]

    def _on_target(self, i: int) -> Array:
        tgt = self.targets[i]
        p, n = self.surface(tgt.direction_head)
        return T_head_coil_on_surface(p, n, tgt.handle_head)

    def T_head_target(self, i: int) -> Array:
        """Coil pose exactly on target ``i`` (no tremor): what a target marker would store."""
        return self._rest[i].copy()

    def segment_at(self, frame: float) -> Segment:
        if self.static:
            return Segment(0.0, np.inf, 0, 0)
        while self._segments[-1].stop <= frame:
            last = self._segments[-1]
            if last.src == last.dst:  # a dwell ends: move to the next target
                length = float(self._rng.integers(self._move[0], self._move[1] + 1))
                nxt = (last.dst + 1) % len(self.targets)
                self._segments.append(Segment(last.stop, last.stop + length, last.dst, nxt))
            else:
                length = float(self._rng.integers(self._dwell[0], self._dwell[1] + 1))
                self._segments.append(Segment(last.stop, last.stop + length, last.dst, last.dst))
        lo, hi = 0, len(self._segments) - 1
        while lo < hi:  # first segment whose stop is beyond the frame
            mid = (lo + hi) // 2
            if self._segments[mid].stop <= frame:
                lo = mid + 1
            else:
                hi = mid
        return self._segments[lo]

    def T_head_coil(self, t: float) -> Array:
        seg = self.segment_at(t * self.fps)
        if seg.src == seg.dst:
            T = self._rest[seg.src]
        else:
            s = smootherstep((t * self.fps - seg.start) / (seg.stop - seg.start))
            a, b = self.targets[seg.src], self.targets[seg.dst]
            d = slerp_unit(a.direction_head, b.direction_head, s)
            h = a.handle_head * (1 - s) + b.handle_head * s
            p, n = self.surface(d)
            T = T_head_coil_on_surface(p, n, h, self.lift_m * np.sin(np.pi * s))
        if self.static:
            return T.copy()
        dx, dy, _ = self._tremor_xy(t)
        yaw = self._tremor_yaw(t)[2]
        return T @ make_T(so3_exp([0.0, 0.0, yaw]), [dx, dy, 0.0])


@dataclass(frozen=True)
class CoilPivot:
    """The coil rocked with ``point_coil`` held still at ``divot_world`` (a coil calibration).

    Tilts about the coil's own x and y axes and a spin about its z axis, each a sinusoid
    of ``cycles[k]`` periods over ``period_s``, applied to the untilted pose ``T_world_base``
    (which puts ``point_coil`` at the divot).
    """

    T_world_base: Array  # (4, 4) true coil frame, untilted
    point_coil: Array  # (3,) the point resting in the divot, true coil frame
    amplitude_rad: Array  # (3,) about x, y, z
    cycles: Array  # (3,)
    period_s: float

    @property
    def divot_world(self) -> Array:
        return self.T_world_base[:3, :3] @ self.point_coil + self.T_world_base[:3, 3]

    def T_world_coil(self, t: float) -> Array:
        phase = 2 * np.pi * self.cycles * t / self.period_s
        phase[1] += np.pi / 2  # x and y out of step: the coil circles, not just sways
        w = self.amplitude_rad * np.sin(phase)
        R = self.T_world_base[:3, :3] @ so3_exp([w[0], w[1], 0.0]) @ so3_exp([0.0, 0.0, w[2]])
        return make_T(R, self.divot_world - R @ self.point_coil)
