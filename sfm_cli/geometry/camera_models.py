"""COLMAP's camera models: the one table of them; projection, undistortion and Jacobians.

``CAMERA_MODELS`` holds every COLMAP model (id, name, parameter names in COLMAP's order,
which are focal, principal point and distortion); our projection supports those marked
``projected`` (``PROJECTED_MODELS``), the others are only read and written. The formulas are
COLMAP's (src/colmap/sensor/models.h). A camera-frame point (x, y, z) has normalized
coordinates u = x / z, v = y / z; the distortion moves them to

    ud = u + u (k1 r2 + k2 r2^2) + 2 p1 u v + p2 (r2 + 2 u^2)
    vd = v + v (k1 r2 + k2 r2^2) + 2 p2 u v + p1 (r2 + 2 v^2),     r2 = u^2 + v^2,

and the pixel is (fx ud + cx, fy vd + cy) in COLMAP's pixel convention. SIMPLE_RADIAL has
k1 = k only, RADIAL k1 and k2, OPENCV all four; the pinhole models none. Parameters may be
given once, shape (P,), or per point, shape (N, P).

    CAMERA_MODELS["OPENCV"].param_names, CAMERA_MODELS_BY_ID[4].name   # the table
    params = default_params("SIMPLE_RADIAL", focal=1200.0, width=1600, height=1200)
    xy = project("SIMPLE_RADIAL", params, points_cam)                 # (N, 2) pixels
    uv = pixel_to_normalized("SIMPLE_RADIAL", params, xy)             # (N, 2): x/z, y/z
    xy, J_point, J_params = project_jacobians("SIMPLE_RADIAL", params, points_cam)
    params[list(focal_indices("SIMPLE_RADIAL"))]                       # which are which

Undistortion is Newton's method on the distortion (COLMAP iterates too), to 1e-13 in
normalized coordinates for realistic lenses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraModel:
    """One COLMAP camera model: its id and name, and where its parameter vector keeps what."""

    model_id: int
    name: str
    param_names: tuple[str, ...]  # in COLMAP's order
    focal: tuple[int, ...]  # one shared f, or fx, fy
    principal_point: tuple[int, ...]  # cx, cy
    distortion: tuple[int, ...] = ()
    # For each distortion index, which generic coefficient (K1, K2, P1, P2) it is: the
    # projection below evaluates that one formula for every model it supports.
    coefficient: tuple[int, ...] = ()
    projected: bool = False  # whether project / pixel_to_normalized support it

    @property
    def num_params(self) -> int:
        return len(self.param_names)

    @property
    def has_separate_focals(self) -> bool:
        """fx and fy (else one f)."""
        return len(self.focal) == 2


K1, K2, P1, P2 = range(4)  # the generic distortion coefficients, in OpenCV's order

# Every model COLMAP knows (src/colmap/sensor/models.h; pycolmap 4.2.1 lists the same, and
# tests/test_camera_models.py checks the installed one), by id. Those we cannot project are
# listed too, so that COLMAP models holding them are read and written, and refused only
# where a projection is needed. A new model is one entry here plus its projection formulas.
_TABLE = (
    CameraModel(0, "SIMPLE_PINHOLE", ("f", "cx", "cy"), (0,), (1, 2), projected=True),
    CameraModel(1, "PINHOLE", ("fx", "fy", "cx", "cy"), (0, 1), (2, 3), projected=True),
    CameraModel(2, "SIMPLE_RADIAL", ("f", "cx", "cy", "k"), (0,), (1, 2), (3,), (K1,),
                projected=True),
    CameraModel(3, "RADIAL", ("f", "cx", "cy", "k1", "k2"), (0,), (1, 2), (3, 4), (K1, K2),
                projected=True),
    CameraModel(4, "OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"), (0, 1), (2, 3),
                (4, 5, 6, 7), (K1, K2, P1, P2), projected=True),
    CameraModel(5, "OPENCV_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
                (0, 1), (2, 3), (4, 5, 6, 7)),
    CameraModel(6, "FULL_OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4",
                                   "k5", "k6"), (0, 1), (2, 3), tuple(range(4, 12))),
    CameraModel(7, "FOV", ("fx", "fy", "cx", "cy", "omega"), (0, 1), (2, 3), (4,)),
    CameraModel(8, "SIMPLE_RADIAL_FISHEYE", ("f", "cx", "cy", "k"), (0,), (1, 2), (3,)),
    CameraModel(9, "RADIAL_FISHEYE", ("f", "cx", "cy", "k1", "k2"), (0,), (1, 2), (3, 4)),
    CameraModel(10, "THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2",
                                           "k3", "k4", "sx1", "sy1"),
                (0, 1), (2, 3), tuple(range(4, 12))),
    CameraModel(11, "RAD_TAN_THIN_PRISM_FISHEYE",
                ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0",
                 "s1", "s2", "s3"), (0, 1), (2, 3), tuple(range(4, 16))),
    CameraModel(12, "SIMPLE_DIVISION", ("f", "cx", "cy", "k"), (0,), (1, 2), (3,)),
    CameraModel(13, "DIVISION", ("fx", "fy", "cx", "cy", "k"), (0, 1), (2, 3), (4,)),
    CameraModel(14, "SIMPLE_FISHEYE", ("f", "cx", "cy"), (0,), (1, 2)),
    CameraModel(15, "FISHEYE", ("fx", "fy", "cx", "cy"), (0, 1), (2, 3)),
    CameraModel(16, "EUCM", ("fx", "fy", "cx", "cy", "alpha", "beta"), (0, 1), (2, 3), (4, 5)),
    # A spherical model: its two parameters are the image size, there is no focal length.
    CameraModel(17, "EQUIRECTANGULAR", ("w", "h"), (), ()),
)

CAMERA_MODELS = {model.name: model for model in _TABLE}  # every COLMAP model, by name
CAMERA_MODELS_BY_ID = {model.model_id: model for model in _TABLE}
PROJECTED_MODELS = tuple(model.name for model in _TABLE if model.projected)

# Undistortion stops when no normalized coordinate moves by more than this (about 1e-10 px
# at a focal length of 1000), or after _UNDISTORT_MAX_ITERATIONS Newton steps.
_UNDISTORT_STEP_TOLERANCE = 1e-13
_UNDISTORT_MAX_ITERATIONS = 100


def _colmap_model(name: str) -> CameraModel:
    try:
        return CAMERA_MODELS[name]
    except KeyError:
        raise ValueError(f"unknown camera model {name!r}; known: {', '.join(CAMERA_MODELS)}") \
            from None


def _projected(name: str) -> CameraModel:
    model = CAMERA_MODELS.get(name)
    if model is None or not model.projected:
        raise ValueError(f"unknown camera model {name!r}; known: {', '.join(PROJECTED_MODELS)}")
    return model


def _checked(model: CameraModel, params: np.ndarray) -> np.ndarray:
    params = np.asarray(params, dtype=np.float64)
    if params.shape[-1] != model.num_params:
        raise ValueError(f"{model.name} takes {model.num_params} parameters, "
                         f"got {params.shape[-1]}")
    return params


def _params(name: str, params: np.ndarray) -> tuple[CameraModel, np.ndarray]:
    model = _projected(name)
    return model, _checked(model, params)


# --- parameter bookkeeping of the models we project ------------------------------------------

def num_params(model: str) -> int:
    return _projected(model).num_params


def param_names(model: str) -> tuple[str, ...]:
    return _projected(model).param_names


def focal_indices(model: str) -> tuple[int, ...]:
    return _projected(model).focal


def principal_point_indices(model: str) -> tuple[int, ...]:
    return _projected(model).principal_point


def distortion_indices(model: str) -> tuple[int, ...]:
    return _projected(model).distortion


def focal_length(model: str, params: np.ndarray) -> float | np.ndarray:
    """The mean focal length in pixels (per row for per-point parameters)."""
    layout, params = _params(model, params)
    f = np.mean(params[..., list(layout.focal)], axis=-1)
    return float(f) if f.ndim == 0 else f


def has_nonpositive_focal(model: str, params: np.ndarray) -> bool:
    """Whether a focal length of ``params`` is zero or negative (NaN is left to the callers)."""
    layout, params = _params(model, params)
    return bool(np.any(params[list(layout.focal)] <= 0))


def default_params(model: str, focal: float, width: float, height: float) -> np.ndarray:
    """The focal length given, the principal point at the image centre, no distortion."""
    layout = _projected(model)
    params = np.zeros(layout.num_params)
    params[list(layout.focal)] = focal
    params[list(layout.principal_point)] = (0.5 * width, 0.5 * height)
    return params


def from_K(model: str, K: np.ndarray) -> np.ndarray:
    """Parameters from a 3x3 calibration matrix, no distortion (one-focal models: the mean)."""
    K = np.asarray(K, dtype=np.float64)
    layout = _projected(model)
    params = np.zeros(layout.num_params)
    fx, fy = K[0, 0], K[1, 1]
    params[list(layout.focal)] = (fx, fy) if layout.has_separate_focals else 0.5 * (fx + fy)
    params[list(layout.principal_point)] = (K[0, 2], K[1, 2])
    return params


def opencv_distortion(model: str, params: np.ndarray) -> np.ndarray:
    """OpenCV's (k1, k2, p1, p2) of one parameter vector: zeros where the model has none."""
    layout, params = _params(model, params)
    coefficients = np.zeros(4)
    for index, slot in zip(layout.distortion, layout.coefficient):
        coefficients[slot] = params[index]
    return coefficients


# --- any COLMAP model ------------------------------------------------------------------------

def to_K(model: str, params: np.ndarray) -> np.ndarray:
    """The 3x3 calibration matrix (distortion left out), for any COLMAP model with a focal."""
    layout = _colmap_model(model)
    params = _checked(layout, params)
    if not layout.focal:
        raise ValueError(f"{model} has no focal length, hence no calibration matrix")
    fx, fy = params[layout.focal[0]], params[layout.focal[-1]]
    cx, cy = params[layout.principal_point[0]], params[layout.principal_point[1]]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# --- distortion on normalized coordinates ----------------------------------------------------

def _coefficients(layout: CameraModel, params: np.ndarray) -> list:
    """(k1, k2, p1, p2), each a scalar or an (N,) array; 0.0 where the model has none."""
    coeffs: list = [0.0, 0.0, 0.0, 0.0]
    for index, slot in zip(layout.distortion, layout.coefficient):
        coeffs[slot] = params[..., index]
    return coeffs


def _distort(layout: CameraModel, coeffs: list, u: np.ndarray, v: np.ndarray):
    if not layout.distortion:
        return u, v
    k1, k2, p1, p2 = coeffs
    u2, v2, uv = u * u, v * v, u * v
    r2 = u2 + v2
    radial = k1 * r2 + k2 * (r2 * r2)
    ud = u + u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2)
    vd = v + v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2)
    return ud, vd


def _distortion_jacobian(coeffs: list, u: np.ndarray, v: np.ndarray):
    """d(ud, vd)/d(u, v) as its four entries (d00, d01, d10, d11)."""
    k1, k2, p1, p2 = coeffs
    r2 = u * u + v * v
    radial = k1 * r2 + k2 * (r2 * r2)
    dradial = 2.0 * (k1 + 2.0 * k2 * r2)  # d radial / d(u, v) = dradial * (u, v)
    cross = dradial * u * v
    d00 = 1.0 + radial + dradial * u * u + 2.0 * p1 * v + 6.0 * p2 * u
    d11 = 1.0 + radial + dradial * v * v + 2.0 * p2 * u + 6.0 * p1 * v
    d01 = cross + 2.0 * p1 * u + 2.0 * p2 * v
    d10 = cross + 2.0 * p2 * v + 2.0 * p1 * u
    return d00, d01, d10, d11


def _coefficient_jacobian(slot: int, u: np.ndarray, v: np.ndarray):
    """d(ud, vd)/d(coefficient) of the generic coefficient ``slot`` (k1, k2, p1, p2)."""
    r2 = u * u + v * v
    if slot == 0:
        return u * r2, v * r2
    if slot == 1:
        return u * r2 * r2, v * r2 * r2
    if slot == 2:
        return 2.0 * u * v, r2 + 2.0 * v * v
    return r2 + 2.0 * u * u, 2.0 * u * v


def _undistort(layout: CameraModel, coeffs: list, ud: np.ndarray, vd: np.ndarray):
    """Newton's method on distort(u, v) = (ud, vd), started at the distorted point."""
    u, v = ud.copy(), vd.copy()
    if not layout.distortion:
        return u, v
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(_UNDISTORT_MAX_ITERATIONS):
            fu, fv = _distort(layout, coeffs, u, v)
            eu, ev = fu - ud, fv - vd
            d00, d01, d10, d11 = _distortion_jacobian(coeffs, u, v)
            det = d00 * d11 - d01 * d10
            step_u = (d11 * eu - d01 * ev) / det
            step_v = (d00 * ev - d10 * eu) / det
            u -= step_u
            v -= step_v
            # Points past the fold of a strong distortion may not converge (nor exist):
            # they end up non-finite and must not hold the others back.
            step = np.maximum(np.abs(step_u), np.abs(step_v))
            if not np.any(step[np.isfinite(step)] > _UNDISTORT_STEP_TOLERANCE):
                break
    return u, v


# --- projection, component-wise -------------------------------------------------------------

def _pinhole(layout: CameraModel, params: np.ndarray):
    """(fx, fy, cx, cy), each a scalar or an (N,) array."""
    return (params[..., layout.focal[0]], params[..., layout.focal[-1]],
            params[..., layout.principal_point[0]], params[..., layout.principal_point[1]])


def project_components(model: str, params: np.ndarray, x: np.ndarray, y: np.ndarray,
                       z: np.ndarray, jacobians: bool = False):
    """``project`` on separate coordinate arrays (N,), for callers that keep components apart
    (bundle adjustment): returns (px, py), and with ``jacobians``

        J_point:  ((dpx/dx, dpx/dy, dpx/dz), (dpy/dx, dpy/dy, dpy/dz)),
        J_params: per parameter index, (dpx/dparam, dpy/dparam),

    each entry an (N,) array or a scalar (0.0 or 1.0) where it does not depend on the point.
    """
    layout, params = _params(model, params)
    inv_z = 1.0 / z
    u, v = x * inv_z, y * inv_z
    coeffs = _coefficients(layout, params)
    ud, vd = _distort(layout, coeffs, u, v)
    fx, fy, cx, cy = _pinhole(layout, params)
    px, py = fx * ud + cx, fy * vd + cy
    if not jacobians:
        return px, py

    if layout.distortion:
        d00, d01, d10, d11 = _distortion_jacobian(coeffs, u, v)
        sx, sy = fx * inv_z, fy * inv_z
        # d(u, v)/d(x, y, z) = [[1, 0, -u], [0, 1, -v]] / z, folded in.
        J_point = ((sx * d00, sx * d01, -sx * (d00 * u + d01 * v)),
                   (sy * d10, sy * d11, -sy * (d10 * u + d11 * v)))
    else:
        sx, sy = fx * inv_z, fy * inv_z
        zero = np.zeros_like(u)
        J_point = ((sx, zero, -sx * u), (zero, sy, -sy * v))

    J_params: list = [(0.0, 0.0)] * layout.num_params
    if layout.has_separate_focals:
        J_params[layout.focal[0]] = (ud, 0.0)
        J_params[layout.focal[1]] = (0.0, vd)
    else:
        J_params[layout.focal[0]] = (ud, vd)
    J_params[layout.principal_point[0]] = (1.0, 0.0)
    J_params[layout.principal_point[1]] = (0.0, 1.0)
    for index, slot in zip(layout.distortion, layout.coefficient):
        du, dv = _coefficient_jacobian(slot, u, v)
        J_params[index] = (fx * du, fy * dv)
    return px, py, J_point, J_params


# --- public projection -----------------------------------------------------------------------

def normalized_to_pixel(model: str, params: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Normalized coordinates (N, 2) (x/z, y/z) to pixels (N, 2): distortion, then K."""
    layout, params = _params(model, params)
    uv = np.asarray(uv, dtype=np.float64)
    ud, vd = _distort(layout, _coefficients(layout, params), uv[:, 0], uv[:, 1])
    fx, fy, cx, cy = _pinhole(layout, params)
    return np.stack([fx * ud + cx, fy * vd + cy], axis=-1)


def pixel_to_normalized(model: str, params: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) to undistorted normalized coordinates (N, 2), the inverse of the above."""
    layout, params = _params(model, params)
    xy = np.asarray(xy, dtype=np.float64)
    fx, fy, cx, cy = _pinhole(layout, params)
    ud, vd = (xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy
    u, v = _undistort(layout, _coefficients(layout, params), ud, vd)
    return np.stack([u, v], axis=-1)


def project(model: str, params: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) to pixels (N, 2). Points need z > 0 to mean anything."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    uv = points_cam[:, :2] / points_cam[:, 2:3]
    return normalized_to_pixel(model, params, uv)


def project_jacobians(
    model: str, params: np.ndarray, points_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (N, 2) with their Jacobians w.r.t. the camera-frame point (N, 2, 3) and the
    parameters (N, 2, P), all analytic."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    n = len(points_cam)
    px, py, J_point_rows, J_params_cols = project_components(
        model, params, points_cam[:, 0], points_cam[:, 1], points_cam[:, 2], jacobians=True)
    J_point = np.empty((n, 2, 3))
    J_params = np.empty((n, 2, len(J_params_cols)))
    for k in range(2):  # over the pixel's two coordinates
        for j in range(3):
            J_point[:, k, j] = J_point_rows[k][j]
        for j, column in enumerate(J_params_cols):
            J_params[:, k, j] = column[k]
    return np.stack([px, py], axis=-1), J_point, J_params
