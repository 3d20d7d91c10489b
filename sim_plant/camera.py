"""The simulated PSD camera: true projection, sensor window, noise, frame rate and latency.

A position-sensitive detector (the paper's Hamamatsu C5949) reports the light spot's position on its sensor
as two voltages per feature point. Here each point is the TRUE camera geometry of
:mod:`dual_space_controller.core.camera_model` plus what makes a real sensor different from the geometry:

- a sensor window (field of view) [h_min, h_max] x [v_min, v_max] (V) per point: outside it, or behind the
  camera, the PSD gives no valid position, and the point's two coordinates are NaN (never a clipped value);
- Gaussian noise of standard deviation ``noise_std`` (V) on each coordinate, from a seeded numpy Generator;
- frames captured at t_k = k / frame_rate (s), each available ``latency`` (s) after its capture.

Visibility is decided from the TRUE (noise-free) projection, so noise never turns an invisible point visible
or a visible one invisible; a visible point's noisy value may therefore lie slightly outside its window.

The object is driven by a discrete-time loop that calls, every control step, ``update(t, r)`` then
``latest(t)``; the offline closed loop and the ROS camera node use it the same way.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from dual_space_controller.core.camera_model import AffineCamera, StackedCameras, camera_from_params
from dual_space_controller.core.errors import ConfigError, MeasurementError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

__all__ = ['TIME_EPS', 'Frame', 'PsdCamera']

#: Tolerance of time comparisons (s). Loop times computed as k * dt in floating point differ from the exact
#: multiples by ~1e-16 t; 1 ns is far below any frame period or latency and far above that rounding.
TIME_EPS = 1e-9

_NOISE_BATCH = 256  # frames of normal samples drawn per refill of the noise buffer


def _frozen(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    a.flags.writeable = False
    return a


class Frame(NamedTuple):
    """One PSD frame: ``values`` (2m,) in V, NaN for points not visible; ``visible`` (m,); ``capture_time`` s.

    Immutable; the arrays are read-only. (A NamedTuple: one is built per frame, at up to the control rate.)
    """

    capture_time: float
    values: FloatArray
    visible: BoolArray

    @property
    def m(self) -> int:
        """Number of feature points."""
        return int(self.visible.shape[0])


class PsdCamera:
    """Discrete-time simulated PSD camera of m feature points.

    Frames are due at t_k = k / frame_rate (s), k = 0, 1, ...: ``update(t, r)`` captures one frame if
    t >= t_k for the next due k (using the marker position r (m) given at time t, with capture_time = t), then
    moves k past t (frames that fell between two updates are lost, as when a loop runs slower than the
    camera). A frame captured at t_c is returned by ``latest(t)`` for t >= t_c + latency, and not before.
    With latency 0 and frame_rate equal to the loop rate, ``latest(t)`` right after ``update(t, r)`` returns
    the projection of r at t.

    Times must not decrease between calls (``reset`` starts over).
    """

    def __init__(self, cameras: StackedCameras, fov: npt.ArrayLike, *, noise_std: float = 0.0, seed: int = 0,
                 frame_rate: float = 1000.0, latency: float = 0.0) -> None:
        """``fov``: (m, 4) rows [h_min, h_max, v_min, v_max] in V, one per feature point."""
        self.cameras = cameras
        self.m: int = cameras.m
        w = np.array(fov, dtype=np.float64)
        if w.shape != (self.m, 4):
            raise ValueError(f'fov must have shape ({self.m}, 4): [h_min, h_max, v_min, v_max] per point, '
                             f'got {w.shape}')
        if not np.all(np.isfinite(w)) or np.any(w[:, 0] >= w[:, 1]) or np.any(w[:, 2] >= w[:, 3]):
            raise ValueError('fov rows must be finite with h_min < h_max and v_min < v_max, '
                             f'got {w.tolist()}')
        w.flags.writeable = False
        self.fov: FloatArray = w
        # Per point: (h_min, h_max, v_min, v_max) as floats for the per-frame test.
        self._win: tuple[tuple[float, float, float, float], ...] = tuple(
            (float(a), float(b), float(c), float(d)) for a, b, c, d in w.tolist())
        # affine cameras have no "behind": the per-point depth test is skipped for them
        self._needs_depth = tuple(not isinstance(c, AffineCamera) for c in cameras.cameras)
        # one affine camera: the projection on floats
        self._affine1 = cameras.cameras[0] if self.m == 1 and isinstance(cameras.cameras[0], AffineCamera) else None
        # the visibility arrays of a single point, shared (read-only)
        self._vis1 = {v: _frozen(np.array([v], dtype=np.bool_)) for v in (False, True)}
        if not (math.isfinite(frame_rate) and frame_rate > 0.0):
            raise ValueError(f'frame_rate must be > 0 (Hz), got {frame_rate}')
        self.frame_rate = float(frame_rate)  # Hz
        self.noise_std = noise_std  # V (validated by the property)
        self.latency = latency  # s
        self.seed = int(seed)
        self.reset()

    @classmethod
    def from_params(cls, flat: Mapping[str, Any]) -> PsdCamera:
        """Build from the validated flat parameters of ``sim_plant.params.CAMERA_PARAMS``."""
        cams = camera_from_params(flat, '')
        cols = []
        for k in ('h_min', 'h_max', 'v_min', 'v_max'):
            name = f'fov.{k}'
            vals = flat[name]
            if len(vals) != cams.m:
                raise ConfigError(name, vals,
                                  f'must have {cams.m} elements (one per feature point, m = len(model))')
            cols.append(vals)
        for i in range(cams.m):
            if not cols[0][i] < cols[1][i]:
                raise ConfigError('fov.h_min', flat['fov.h_min'],
                                  f'point {i}: must be < fov.h_max = {cols[1][i]!r}')
            if not cols[2][i] < cols[3][i]:
                raise ConfigError('fov.v_min', flat['fov.v_min'],
                                  f'point {i}: must be < fov.v_max = {cols[3][i]!r}')
        for name, ok, rule in (('noise_std', flat['noise_std'] >= 0.0, 'must be >= 0 (V)'),
                               ('frame_rate', flat['frame_rate'] > 0.0, 'must be > 0 (Hz)'),
                               ('latency', flat['latency'] >= 0.0, 'must be >= 0 (s)'),
                               ('seed', flat['seed'] >= 0, 'must be >= 0')):
            if not ok:
                raise ConfigError(name, flat[name], rule)
        return cls(cams, np.array(cols).T, noise_std=flat['noise_std'], seed=flat['seed'],
                   frame_rate=flat['frame_rate'], latency=flat['latency'])

    # ----------------------------------------------------------------------------------------------------

    @property
    def noise_std(self) -> float:
        """Standard deviation of the noise on each coordinate (V); may be changed between frames."""
        return self._noise_std

    @noise_std.setter
    def noise_std(self, value: float) -> None:
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f'noise_std must be finite and >= 0 (V), got {value}')
        self._noise_std = float(value)

    @property
    def latency(self) -> float:
        """Delay from capture to availability (s); a change applies to frames in flight too."""
        return self._latency

    @latency.setter
    def latency(self, value: float) -> None:
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f'latency must be finite and >= 0 (s), got {value}')
        self._latency = float(value)

    def reset(self) -> None:
        """Forget all frames, restart the frame counter at k = 0 and the noise generator at ``seed``."""
        self._rng = np.random.default_rng(self.seed)
        self._noise = np.empty(0)
        self._noise_i = 0
        self._next_k = 0  # index of the next due frame
        self._last_t = -math.inf
        self._pending: deque[Frame] = deque()
        self._latest: Frame | None = None
        self.frames_captured = 0

    def _draw(self, n: int) -> FloatArray:
        """The next n standard normal samples of the seeded stream (drawn in batches)."""
        if self._noise_i + n > self._noise.shape[0]:
            self._noise = self._rng.standard_normal(max(n, 2 * self.m * _NOISE_BATCH))
            self._noise_i = 0
        out = self._noise[self._noise_i:self._noise_i + n]
        self._noise_i += n
        return out

    def measure(self, r: FloatArray) -> tuple[FloatArray, BoolArray]:
        """One measurement of the marker at r (m): values (2m,) in V, NaN where not visible; visible (m,).

        Point i is visible iff r is in front of camera i and its TRUE projection x_i lies in the window
        (boundaries included); noise is added to visible points only.
        """
        if self._affine1 is not None:    # the default world: one affine camera, on floats
            if r.shape != (2,):
                raise MeasurementError(f'r must have shape (2,), got {r.shape}')
            xh, xv = self._affine1.project_floats(*r.tolist())
            h0, h1, v0, v1 = self._win[0]
            seen = h0 <= xh <= h1 and v0 <= xv <= v1
            x = np.array((xh, xv)) if seen else np.array((math.nan, math.nan))
            if self._noise_std > 0.0:
                x += self._noise_std * self._draw(2)
            return x, self._vis1[seen]
        x = self.cameras.project(r)  # a new array (V)
        vals = x.tolist()
        vis = [False] * self.m
        for i, (h0, h1, v0, v1) in enumerate(self._win):
            xh, xv = vals[2 * i], vals[2 * i + 1]
            vis[i] = h0 <= xh <= h1 and v0 <= xv <= v1 and (not self._needs_depth[i]
                                                            or self.cameras.cameras[i].in_front(r))
            if not vis[i]:
                x[2 * i] = x[2 * i + 1] = math.nan
        if self._noise_std > 0.0:
            # drawn for every frame and point, so the stream does not depend on visibility
            noise = self._draw(2 * self.m)
            x += self._noise_std * noise  # NaN + noise stays NaN
        if self.m == 1:
            return x, self._vis1[vis[0]]
        return x, np.array(vis, dtype=np.bool_)

    def update(self, t: float, r: FloatArray) -> None:
        """Capture a frame at time t (s) from the marker position r (m) if one is due: t >= k / frame_rate."""
        if not math.isfinite(t):
            raise MeasurementError(f'time must be finite, got {t}')
        if t < self._last_t - TIME_EPS:
            raise MeasurementError(f'time went backwards: {t} < {self._last_t} (call reset() first)')
        self._last_t = t
        if t + TIME_EPS < self._next_k / self.frame_rate:
            return
        values, visible = self.measure(r)
        values.setflags(write=False)     # (setflags: half the cost of .flags.writeable, every frame)
        if self.m > 1:                   # a single point's visibility arrays are shared and read-only already
            visible.setflags(write=False)
        self._pending.append(Frame(float(t), values, visible))
        self.frames_captured += 1
        # next due frame: the first k with k / frame_rate > t
        self._next_k = max(self._next_k + 1, math.floor((t + TIME_EPS) * self.frame_rate) + 1)

    def latest(self, t: float) -> Frame | None:
        """The most recent frame available at time t (s), capture_time + latency <= t; None if none yet."""
        pending = self._pending
        while pending and pending[0].capture_time + self._latency <= t + TIME_EPS:
            self._latest = pending.popleft()
        return self._latest
