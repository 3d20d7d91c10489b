"""Tests of the camera geometry (dual_space_controller.core.camera_model) and the simulated PSD camera."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dual_space_controller.core.camera_model import (
    AffineCamera,
    CameraModel,
    PinholeCamera,
    StackedCameras,
    camera_from_params,
    camera_param_specs,
)
from dual_space_controller.core.errors import ConfigError, MeasurementError
from dual_space_controller.core.params import ParamTable, read_param_file
from sim_plant.camera import Frame, PsdCamera
from sim_plant.params import CAMERA_PARAMS

CONFIG = Path(__file__).resolve().parent.parent / 'config'

PHI = math.radians(20.0)
R_O = (0.42, 0.18)  # m
X_O = (-0.57, 0.69)  # V
WINDOW = (-0.635, -0.505, 0.625, 0.755)  # V: h_min, h_max, v_min, v_max

# Tolerances.
# Central differences with step FD_STEP: truncation error ~ FD_STEP^2 |x'''| / 6 with |x'''| <~ 1e2 V/m^3 for
# the cameras below (depth >= 0.5 m, focal ~1 V), i.e. ~1e-11, plus rounding ~ eps |x| / FD_STEP ~ 1e-10.
# 1e-7 is well above both and far below any real error (a wrong term is O(1e-2) or more).
FD_STEP = 1e-6  # m (and s for the derivative along r_dot)
FD_TOL = 1e-7
# Algebraic identities evaluated in double precision (round trips, looking_down == affine): a few ulps of
# numbers of size ~1.
EXACT_TOL = 1e-12

plane = st.floats(-0.8, 0.8, allow_nan=False)
velocity = st.floats(-2.0, 2.0, allow_nan=False)


def affine() -> AffineCamera:
    return AffineCamera(1.0, PHI, R_O, X_O)


def tilted() -> PinholeCamera:
    """A camera 1.2 m above the plane z = 0.05 m, tilted 0.3 and 0.2 rad off vertical, anisotropic focal."""
    return PinholeCamera(focal=(0.8, -0.9), principal_point=(0.1, 0.2), position=(0.3, 0.1, 1.2),
                         rpy=(math.pi + 0.3, 0.2, 0.5), marker_height=0.05)


def fd_jacobian(cam: CameraModel, r: np.ndarray) -> np.ndarray:
    cols = [(cam.project(r + FD_STEP * e) - cam.project(r - FD_STEP * e)) / (2 * FD_STEP) for e in np.eye(2)]
    return np.column_stack(cols)


def fd_jacobian_dot(cam: CameraModel, r: np.ndarray, r_dot: np.ndarray) -> np.ndarray:
    return (cam.jacobian(r + FD_STEP * r_dot) - cam.jacobian(r - FD_STEP * r_dot)) / (2 * FD_STEP)


# ---------------------------------------------------------------------------------------------------------
# Geometry


def test_affine_matches_design_formula() -> None:
    cam = affine()
    c, s = math.cos(PHI), math.sin(PHI)
    R = np.array([[c, -s], [s, c]])
    r = np.array([0.5, 0.1])
    np.testing.assert_allclose(cam.project(r), R @ (r - R_O) + X_O, atol=EXACT_TOL)
    np.testing.assert_allclose(cam.project(np.array(R_O)), X_O, atol=EXACT_TOL)
    np.testing.assert_allclose(cam.jacobian(r), R, atol=EXACT_TOL)
    np.testing.assert_array_equal(cam.jacobian_dot(r, np.array([1.0, 2.0])), np.zeros((2, 2)))
    assert not cam.jacobian(r).flags.writeable  # shared constant: read-only


def test_pinhole_docstring_example() -> None:
    cam = PinholeCamera(1.0, (0, 0), (0, 0, 1), (math.pi, 0, 0))
    np.testing.assert_allclose(cam.project(np.array([0.1, 0.2])), [0.1, -0.2], atol=EXACT_TOL)
    assert cam.depth(np.array([0.1, 0.2])) == pytest.approx(1.0)


@pytest.mark.parametrize('make', [affine, tilted])
@settings(max_examples=100)
@given(r0=plane, r1=plane, v0=velocity, v1=velocity)
def test_jacobians_match_finite_differences(make: Any, r0: float, r1: float, v0: float, v1: float) -> None:
    cam = make()
    r, r_dot = np.array([r0, r1]), np.array([v0, v1])
    if isinstance(cam, PinholeCamera):
        assume(cam.depth(r) > 0.5)
    np.testing.assert_allclose(cam.jacobian(r), fd_jacobian(cam, r), atol=FD_TOL)
    np.testing.assert_allclose(cam.jacobian_dot(r, r_dot), fd_jacobian_dot(cam, r, r_dot), atol=FD_TOL)


def test_tilted_jacobian_depends_on_r() -> None:
    cam = tilted()
    a, b = np.array([0.0, 0.0]), np.array([0.6, -0.4])
    assert np.abs(cam.jacobian(a) - cam.jacobian(b)).max() > 1e-2
    assert np.abs(cam.jacobian_dot(a, np.array([1.0, 0.5]))).max() > 1e-2


@pytest.mark.parametrize('make', [affine, tilted])
@given(r0=plane, r1=plane)
def test_inverse_round_trip(make: Any, r0: float, r1: float) -> None:
    cam = make()
    r = np.array([r0, r1])
    np.testing.assert_allclose(cam.inverse(cam.project(r)), r, atol=EXACT_TOL)
    x = cam.project(r)
    np.testing.assert_allclose(cam.project(cam.inverse(x)), x, atol=EXACT_TOL)


def test_pinhole_inverse_rejects_rays_that_miss_the_plane_in_front() -> None:
    # Camera above the plane looking up (roll 0: z_c = +z_w): no ray meets the plane in front of it.
    cam = PinholeCamera(1.0, (0, 0), (0, 0, 1), (0, 0, 0))
    with pytest.raises(ValueError, match='in front'):
        cam.inverse(np.array([0.1, 0.1]))
    assert not cam.in_front(np.array([0.0, 0.0]))


@pytest.mark.parametrize(('height', 'z_m'), [(1.0, 0.0), (0.7, 0.12)])
@given(r0=plane, r1=plane, v0=velocity, v1=velocity)
def test_looking_down_pinhole_equals_affine(height: float, z_m: float, r0: float, r1: float, v0: float,
                                            v1: float) -> None:
    a = AffineCamera(1.3, -0.4, (0.3, -0.1), (0.2, 0.5))
    p = PinholeCamera.looking_down(a, height=height, marker_height=z_m)
    r, r_dot = np.array([r0, r1]), np.array([v0, v1])
    assert p.depth(r) == pytest.approx(height, abs=EXACT_TOL)
    np.testing.assert_allclose(p.project(r), a.project(r), atol=EXACT_TOL)
    np.testing.assert_allclose(p.jacobian(r), a.jacobian(r), atol=EXACT_TOL)
    np.testing.assert_allclose(p.jacobian_dot(r, r_dot), 0.0, atol=EXACT_TOL)
    x = a.project(r)
    np.testing.assert_allclose(p.inverse(x), a.inverse(x), atol=EXACT_TOL)


def test_looking_down_camera_is_above_the_plane_looking_down() -> None:
    p = PinholeCamera.looking_down(affine(), height=1.5, marker_height=0.1)
    np.testing.assert_allclose(p.position, [*R_O, 1.6])
    np.testing.assert_allclose(p.R_wc[:, 2], [0.0, 0.0, -1.0], atol=EXACT_TOL)  # optical axis down
    assert np.linalg.det(p.R_wc) == pytest.approx(1.0)


def test_stacked_cameras_shapes_and_blocks() -> None:
    cams = [affine(), tilted(), PinholeCamera.looking_down(affine())]
    s = StackedCameras(cams)
    assert s.m == 3 and len(s) == 3
    r, r_dot = np.array([0.4, 0.2]), np.array([0.3, -0.1])
    x, J, Jd = s.project(r), s.jacobian(r), s.jacobian_dot(r, r_dot)
    assert x.shape == (6,) and J.shape == (6, 2) and Jd.shape == (6, 2)
    for i, c in enumerate(cams):
        np.testing.assert_array_equal(x[2 * i:2 * i + 2], c.project(r))
        np.testing.assert_array_equal(J[2 * i:2 * i + 2], c.jacobian(r))
        np.testing.assert_array_equal(Jd[2 * i:2 * i + 2], c.jacobian_dot(r, r_dot))
    np.testing.assert_array_equal(s.in_front(r), [True, True, True])
    np.testing.assert_allclose(s.inverse(x), r, atol=EXACT_TOL)
    x_partial = x.copy()
    x_partial[0:4] = np.nan  # only the third point visible
    np.testing.assert_allclose(s.inverse(x_partial), r, atol=EXACT_TOL)
    with pytest.raises(MeasurementError):
        s.inverse(np.full(6, np.nan))
    with pytest.raises(MeasurementError):
        s.inverse(x[:4])


def test_project_rows_equals_project_row_by_row_bit_for_bit() -> None:
    """The run table's true image points come from project_rows: the same numbers as project, NaN rows too."""
    rng = np.random.default_rng(3)
    R = np.vstack([rng.uniform(-0.8, 0.8, (200, 2)), np.full((1, 2), np.nan)])
    for cams in ([affine()], [tilted()], [affine(), tilted(), PinholeCamera.looking_down(affine())]):
        s = StackedCameras(cams)
        X = s.project_rows(R)
        assert X.shape == (len(R), 2 * len(cams))
        for r, x in zip(R, X, strict=True):
            assert x.tobytes() == s.project(r).tobytes()
    with pytest.raises(MeasurementError):
        StackedCameras([affine()]).project_rows(R[:, :1])


def test_single_stacked_camera_delegates() -> None:
    a = affine()
    s = StackedCameras([a])
    r = np.array([0.4, 0.2])
    assert s.m == 1
    assert s.project(r).shape == (2,)
    assert s.jacobian(r) is a.jacobian(r)
    with pytest.raises(ValueError):
        StackedCameras([])


def test_shape_errors() -> None:
    with pytest.raises(MeasurementError):
        affine().project(np.zeros(3))
    with pytest.raises(MeasurementError):
        tilted().jacobian_dot(np.zeros(2), np.zeros((2, 1)))
    with pytest.raises(ValueError):
        AffineCamera(0.0, 0.0, (0, 0), (0, 0))
    with pytest.raises(ValueError):
        PinholeCamera(1.0, (0, 0), (0, 0, 0.5), (math.pi, 0, 0), marker_height=0.5)  # camera in the plane


# ---------------------------------------------------------------------------------------------------------
# Shared parameters


def table(prefix: str = 'camera.') -> ParamTable:
    return ParamTable('controller', camera_param_specs(prefix))


def test_default_parameters_are_the_design_world() -> None:
    cams = camera_from_params(table().validate({}), 'camera.')
    assert cams.m == 1
    (a,) = cams.cameras
    assert isinstance(a, AffineCamera)
    assert (a.beta, a.phi) == (1.0, PHI)
    np.testing.assert_array_equal(a.r_o, R_O)
    np.testing.assert_array_equal(a.x_o, X_O)


@given(r0=plane, r1=plane)
def test_default_pinhole_parameters_are_the_same_camera(r0: float, r1: float) -> None:
    t = table()
    aff = camera_from_params(t.validate({}), 'camera.')
    pin = camera_from_params(t.validate({'camera.model': ['pinhole']}), 'camera.')
    assert isinstance(pin.cameras[0], PinholeCamera)
    r = np.array([r0, r1])
    np.testing.assert_allclose(pin.project(r), aff.project(r), atol=EXACT_TOL)


def test_two_point_parameters() -> None:
    over = {'camera.model': ['affine', 'pinhole'], 'camera.beta': [1.0, 2.0], 'camera.phi': [0.1, 0.2],
            'camera.r_o': [0.4, 0.2, 0.0, 0.0], 'camera.x_o': [0.0, 0.0, 1.0, 1.0],
            'camera.focal': [1.0, -1.0, 0.8, -0.9], 'camera.principal_point': [0.0, 0.0, 0.1, 0.2],
            'camera.position': [0.4, 0.2, 1.0, 0.3, 0.1, 1.2],
            'camera.rpy': [math.pi, 0, 0, math.pi + 0.3, 0.2, 0.5],
            'camera.marker_height': [0.0, 0.05]}
    cams = camera_from_params(table().validate(over), 'camera.')
    assert cams.m == 2
    r = np.array([0.3, 0.1])
    np.testing.assert_allclose(cams.project(r)[2:], tilted().project(r), atol=EXACT_TOL)
    np.testing.assert_allclose(cams.project(r)[:2], AffineCamera(1.0, 0.1, (0.4, 0.2), (0, 0)).project(r),
                               atol=EXACT_TOL)


@pytest.mark.parametrize(('name', 'value'), [
    ('camera.beta', [1.0, 1.0]),
    ('camera.r_o', [0.4, 0.2, 0.1, 0.1]),
    ('camera.rpy', [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
    ('camera.marker_height', [0.0, 0.0]),
])
def test_inconsistent_lengths_name_the_parameter(name: str, value: list[float]) -> None:
    flat = table().validate({name: value})
    with pytest.raises(ConfigError) as e:
        camera_from_params(flat, 'camera.')
    assert e.value.name == name


@pytest.mark.parametrize(('name', 'value'), [
    ('camera.model', ['fisheye']),
    ('camera.beta', [0.0]),
    ('camera.r_o', [0.4, 0.2, 0.1]),
    ('camera.focal', [1.0, 0.0]),
    ('camera.position', [0.4, 0.2]),
])
def test_invalid_values_name_the_parameter(name: str, value: list[Any]) -> None:
    with pytest.raises(ConfigError) as e:
        table().validate({name: value})
    assert e.value.name == name


def test_camera_in_the_marker_plane_names_position() -> None:
    flat = table().validate({'camera.model': ['pinhole'], 'camera.position': [0.4, 0.2, 0.0]})
    with pytest.raises(ConfigError) as e:
        camera_from_params(flat, 'camera.')
    assert e.value.name == 'camera.position'


def test_missing_parameter_is_named() -> None:
    flat = table().validate({})
    del flat['camera.x_o']
    with pytest.raises(ConfigError) as e:
        camera_from_params(flat, 'camera.')
    assert e.value.name == 'camera.x_o'


def test_param_spec_defaults_can_be_overridden() -> None:
    specs = {s.name: s for s in camera_param_specs('camera.', defaults={'beta': [0.6]}, read_only=False)}
    assert specs['camera.beta'].default == [0.6]
    assert not specs['camera.beta'].read_only
    assert specs['camera.phi'].units == 'rad'
    with pytest.raises(ValueError):
        camera_param_specs('camera.', defaults={'gamma': [1.0]})


# ---------------------------------------------------------------------------------------------------------
# Simulated PSD camera


def psd(**over: Any) -> PsdCamera:
    return PsdCamera.from_params(CAMERA_PARAMS.validate(over))


def in_window(x: np.ndarray) -> bool:
    h0, h1, v0, v1 = WINDOW
    return bool(h0 <= x[0] <= h1 and v0 <= x[1] <= v1)


def test_default_world_returns_the_projection_at_the_same_step() -> None:
    cam = psd()
    a = affine()
    dt = 0.001
    rng = np.random.default_rng(3)
    for k in range(50):
        t = k * dt
        r = np.array(R_O) + rng.uniform(-0.04, 0.04, size=2)
        cam.update(t, r)
        frame = cam.latest(t)
        assert frame is not None
        assert frame.capture_time == t
        np.testing.assert_array_equal(frame.values, a.project(r))
        np.testing.assert_array_equal(frame.visible, [True])
    assert cam.frames_captured == 50


@settings(max_examples=300)
@given(dx=st.floats(-0.12, 0.12), dy=st.floats(-0.12, 0.12))
def test_fov_gives_nan_outside_and_only_outside(dx: float, dy: float) -> None:
    cam = psd()
    r = np.array([R_O[0] + dx, R_O[1] + dy])
    cam.update(0.0, r)
    frame = cam.latest(0.0)
    assert frame is not None
    x = affine().project(r)
    if in_window(x):
        assert frame.visible.tolist() == [True]
        np.testing.assert_array_equal(frame.values, x)
    else:
        assert frame.visible.tolist() == [False]
        assert np.isnan(frame.values).all()


def test_fov_boundaries_are_visible_and_just_outside_is_not() -> None:
    identity = AffineCamera(1.0, 0.0, (0.0, 0.0), (0.0, 0.0))
    cam = PsdCamera(StackedCameras([identity]), [[-0.1, 0.1, -0.2, 0.2]])
    for k, (rx, ry, visible) in enumerate([(0.1, 0.2, True), (-0.1, -0.2, True), (0.1 + 1e-12, 0.0, False),
                                           (0.0, -0.2 - 1e-12, False), (0.5, 0.5, False)]):
        t = k * 1e-3
        cam.update(t, np.array([rx, ry]))
        frame = cam.latest(t)
        assert frame is not None
        assert bool(frame.visible[0]) is visible, (rx, ry)
        assert np.isnan(frame.values).all() is not visible


def test_point_behind_a_pinhole_camera_is_invisible() -> None:
    # Looking up from 1 m above the plane: the plane is behind it, and the projection of a plane point
    # (through the centre, mirrored) would fall in a window around the principal point.
    cam = PsdCamera(StackedCameras([PinholeCamera(1.0, (0, 0), (0, 0, 1), (0, 0, 0))]), [[-1, 1, -1, 1]])
    r = np.array([0.1, 0.1])
    x = cam.cameras.project(r)
    assert np.abs(x).max() < 1.0  # inside the window: being behind the camera is the only reason
    cam.update(0.0, r)
    frame = cam.latest(0.0)
    assert frame is not None
    assert frame.visible.tolist() == [False]
    assert np.isnan(frame.values).all()


def test_several_points_have_their_own_windows() -> None:
    cams = StackedCameras([affine(), AffineCamera(1.0, 0.0, (0.0, 0.0), (0.0, 0.0))])
    cam = PsdCamera(cams, [WINDOW, (-1.0, 1.0, -1.0, 1.0)])
    r = np.array([0.0, 0.0])  # far outside the first window, inside the second
    cam.update(0.0, r)
    frame = cam.latest(0.0)
    assert frame is not None
    assert frame.visible.tolist() == [False, True]
    assert np.isnan(frame.values[:2]).all()
    np.testing.assert_array_equal(frame.values[2:], [0.0, 0.0])
    assert frame.m == 2


def _record(cam: PsdCamera, rs: np.ndarray, dt: float = 0.001) -> list[Frame]:
    out = []
    for k, r in enumerate(rs):
        cam.update(k * dt, r)
        f = cam.latest(k * dt)
        assert f is not None
        out.append(f)
    return out


def test_seeded_noise_is_reproducible_and_has_the_given_std() -> None:
    rs = np.tile(np.array(R_O), (4000, 1))
    a = _record(psd(noise_std=0.002, seed=11), rs)
    b = _record(psd(noise_std=0.002, seed=11), rs)
    c = _record(psd(noise_std=0.002, seed=12), rs)
    va, vb, vc = (np.array([f.values for f in fr]) for fr in (a, b, c))
    np.testing.assert_array_equal(va, vb)
    assert not np.array_equal(va, vc)
    err = va - np.array(X_O)
    # 8000 samples: the sample std has relative standard error 1/sqrt(2 * 8000) = 0.8 %; 5 % is > 6 sigma.
    assert err.std() == pytest.approx(0.002, rel=0.05)
    assert abs(err.mean()) < 5 * 0.002 / math.sqrt(err.size)
    # reset() restarts the stream
    cam = psd(noise_std=0.002, seed=11)
    first = _record(cam, rs[:10])
    cam.reset()
    again = _record(cam, rs[:10])
    np.testing.assert_array_equal([f.values for f in first], [f.values for f in again])


def test_noise_never_changes_visibility() -> None:
    # Noise (10 mV) comparable to the distance to the edge (points straddle h_max = -0.505 V).
    a = affine()
    r_edge = a.inverse(np.array([-0.505, 0.69]))
    offsets = np.linspace(-0.01, 0.01, 201)
    direction = a.inverse(np.array([-0.504, 0.69])) - r_edge  # +1 mV in x_h
    rs = np.array([r_edge + o * 1000 * direction for o in offsets])
    frames = _record(psd(noise_std=0.01, seed=5), rs)
    for r, f in zip(rs, frames, strict=True):
        truth = in_window(a.project(r))
        assert f.visible.tolist() == [truth]
        assert np.isnan(f.values).all() is not truth
    visible = np.array([f.visible[0] for f in frames])
    assert visible.any() and not visible.all()
    # some visible noisy values do lie outside the window (they are not clipped)
    assert any(f.values[0] > -0.505 for f in frames if f.visible[0])


def test_frame_rate_and_latency() -> None:
    cam = psd(frame_rate=100.0, latency=0.0035)
    dt = 0.001
    seen: dict[int, float | None] = {}
    for k in range(60):
        t = k * dt
        cam.update(t, np.array([0.42 + 0.001 * k, 0.18]))
        f = cam.latest(t)
        seen[k] = None if f is None else f.capture_time
    # frames captured at 0, 10, 20, ... ms, each available 3.5 ms later, i.e. from the step at +4 ms
    assert all(seen[k] is None for k in range(4))
    for k in range(4, 60):
        expected_capture = 0.01 * ((k - 4) // 10)
        assert seen[k] == pytest.approx(expected_capture, abs=1e-12), k
    assert cam.frames_captured == 6


def test_frame_is_not_returned_before_its_latency() -> None:
    cam = psd(latency=0.002)
    r1, r2 = np.array([0.42, 0.18]), np.array([0.43, 0.18])
    cam.update(0.0, r1)
    assert cam.latest(0.0) is None
    assert cam.latest(0.0019) is None
    f = cam.latest(0.002)
    assert f is not None and f.capture_time == 0.0
    np.testing.assert_array_equal(f.values, affine().project(r1))
    cam.update(0.001, r2)
    assert cam.latest(0.0029).capture_time == 0.0  # type: ignore[union-attr]
    assert cam.latest(0.003).capture_time == 0.001  # type: ignore[union-attr]


def test_loop_slower_than_camera_loses_frames() -> None:
    cam = psd(frame_rate=1000.0)
    times = [0.0, 0.0025, 0.005, 0.0051]
    captured = []
    for t in times:
        n = cam.frames_captured
        cam.update(t, np.array(R_O))
        captured.append(cam.frames_captured - n)
    assert captured == [1, 1, 1, 0]  # 0.0051 < next due frame at 0.006


def test_time_must_not_go_backwards() -> None:
    cam = psd()
    cam.update(0.01, np.array(R_O))
    with pytest.raises(MeasurementError):
        cam.update(0.005, np.array(R_O))
    with pytest.raises(MeasurementError):
        cam.update(math.nan, np.array(R_O))
    cam.reset()
    cam.update(0.005, np.array(R_O))


def test_frames_are_read_only() -> None:
    cam = psd()
    cam.update(0.0, np.array(R_O))
    f = cam.latest(0.0)
    assert f is not None
    with pytest.raises(ValueError):
        f.values[0] = 1.0


@pytest.mark.parametrize(('over', 'name'), [
    ({'fov.h_min': [-0.5]}, 'fov.h_min'),
    ({'fov.v_max': [0.6]}, 'fov.v_min'),
    ({'fov.v_max': [0.755, 0.8]}, 'fov.v_max'),
    ({'beta': [1.0, 1.0]}, 'beta'),
])
def test_camera_from_params_errors_name_the_parameter(over: dict[str, Any], name: str) -> None:
    flat = CAMERA_PARAMS.validate(over)
    with pytest.raises(ConfigError) as e:
        PsdCamera.from_params(flat)
    assert e.value.name == name


@pytest.mark.parametrize(('name', 'value'), [
    ('noise_std', -0.1), ('frame_rate', 0.0), ('latency', -0.001), ('seed', -1), ('seed', 1.5),
])
def test_camera_validation_errors_name_the_parameter(name: str, value: Any) -> None:
    with pytest.raises(ConfigError) as e:
        CAMERA_PARAMS.validate({name: value})
    assert e.value.name == name


def test_camera_param_file_lists_every_parameter_at_its_default() -> None:
    params = read_param_file(CONFIG / 'psd_camera.yaml')['psd_camera']
    assert set(params) == set(CAMERA_PARAMS.specs)
    assert CAMERA_PARAMS.validate(params) == CAMERA_PARAMS.defaults()
    for name, spec in CAMERA_PARAMS.specs.items():
        if spec.type.startswith('double'):
            values = params[name] if isinstance(params[name], list) else [params[name]]
            assert all(isinstance(x, float) for x in values), name


def test_default_fov_is_the_design_window() -> None:
    cam = psd()
    np.testing.assert_array_equal(cam.fov, [WINDOW])
    # the Cartesian region's centre projects to the window's centre
    centre = [(WINDOW[0] + WINDOW[1]) / 2, (WINDOW[2] + WINDOW[3]) / 2]
    np.testing.assert_allclose(cam.cameras.project(np.array(R_O)), centre, atol=EXACT_TOL)
