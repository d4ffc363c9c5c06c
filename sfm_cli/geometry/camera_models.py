"""COLMAP's camera models: the one table of them; projection, undistortion and Jacobians.

``CAMERA_MODELS`` holds every COLMAP model (id, name, parameter names in COLMAP's order,
which are focal, principal point and distortion); our projection supports those marked
``projected`` (``PROJECTED_MODELS``), the others are only read and written. The formulas are
COLMAP's (src/colmap/sensor/models.h). A camera-frame point (x, y, z) has normalized
coordinates u = x / z, v = y / z. A fisheye model first maps them to the equidistant
projection, (u, v) * atan(r) / r with r = |(u, v)| (the angle from the optical axis); every
model then moves the point (a, b) (the normalized or the fisheye one) by one generic
distortion of radial, tangential and thin-prism terms,

    s  = (1 + K1 r2 + K2 r2^2 + K3 r2^3 + K4 r2^4) / (1 + D1 r2 + D2 r2^2 + D3 r2^3)
    ad = a s + 2 P1 a b + P2 (r2 + 2 a^2) + S1 r2
    bd = b s + 2 P2 a b + P1 (r2 + 2 b^2) + S2 r2,              r2 = a^2 + b^2,

and the pixel is (fx ad + cx, fy bd + cy) in COLMAP's pixel convention. Each model's
distortion parameters are some of these coefficients (the others zero): SIMPLE_RADIAL has K1
only, RADIAL K1 and K2, OPENCV K1 K2 P1 P2, FULL_OPENCV K1 K2 P1 P2 K3 and D1 D2 D3 (its k4
k5 k6), OPENCV_FISHEYE K1..K4 after the fisheye map, SIMPLE_RADIAL_FISHEYE K1,
RADIAL_FISHEYE K1 K2, THIN_PRISM_FISHEYE K1 K2 P1 P2 K3 K4 S1 S2; the pinhole models and
SIMPLE_FISHEYE / FISHEYE none. Parameters may be given once, shape (P,), or per point,
shape (N, P).

    CAMERA_MODELS["OPENCV"].param_names, CAMERA_MODELS_BY_ID[4].name   # the table
    params = default_params("SIMPLE_RADIAL", focal=1200.0, width=1600, height=1200)
    xy = project("SIMPLE_RADIAL", params, points_cam)                 # (N, 2) pixels
    uv = pixel_to_normalized("SIMPLE_RADIAL", params, xy)             # (N, 2): x/z, y/z
    xy, J_point, J_params = project_jacobians("SIMPLE_RADIAL", params, points_cam)
    params[list(focal_indices("SIMPLE_RADIAL"))]                       # which are which

Undistortion is Newton's method on the distortion (COLMAP iterates too), to 1e-13 in
normalized coordinates for realistic lenses, then the inverse fisheye map (tan(t) / t); a
pixel whose ray is 90 degrees or more off the optical axis has no normalized coordinates
(NaN).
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
    # For each distortion index, which generic coefficient (K1, K2, ..., S2) it is: the
    # projection below evaluates that one formula for every model it supports.
    coefficient: tuple[int, ...] = ()
    projected: bool = False  # whether project / pixel_to_normalized support it
    fisheye: bool = False  # the equidistant map before the distortion

    @property
    def num_params(self) -> int:
        return len(self.param_names)

    @property
    def has_separate_focals(self) -> bool:
        """fx and fy (else one f)."""
        return len(self.focal) == 2

    @property
    def opencv_compatible(self) -> bool:
        """Whether OpenCV's (k1, k2, p1, p2) hold the whole distortion (cv2.undistortPoints)."""
        return not self.fisheye and all(slot in _OPENCV_SLOTS for slot in self.coefficient)


# The generic distortion coefficients: K1..K4 of the radial numerator (r2, r4, r6, r8), P1 and
# P2 tangential, D1..D3 of the radial denominator (r2, r4, r6), S1 and S2 thin prism. The
# first four are OpenCV's (k1, k2, p1, p2), in OpenCV's order.
K1, K2, P1, P2, K3, K4, D1, D2, D3, S1, S2 = range(11)
_OPENCV_SLOTS = (K1, K2, P1, P2)
_NUMERATOR = (K1, K2, K3, K4)  # the coefficient of r2^1, r2^2, ...
_DENOMINATOR = (D1, D2, D3)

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
                (0, 1), (2, 3), (4, 5, 6, 7), (K1, K2, K3, K4), projected=True, fisheye=True),
    CameraModel(6, "FULL_OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4",
                                   "k5", "k6"), (0, 1), (2, 3), tuple(range(4, 12)),
                (K1, K2, P1, P2, K3, D1, D2, D3), projected=True),
    CameraModel(7, "FOV", ("fx", "fy", "cx", "cy", "omega"), (0, 1), (2, 3), (4,)),
    CameraModel(8, "SIMPLE_RADIAL_FISHEYE", ("f", "cx", "cy", "k"), (0,), (1, 2), (3,), (K1,),
                projected=True, fisheye=True),
    CameraModel(9, "RADIAL_FISHEYE", ("f", "cx", "cy", "k1", "k2"), (0,), (1, 2), (3, 4),
                (K1, K2), projected=True, fisheye=True),
    CameraModel(10, "THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2",
                                           "k3", "k4", "sx1", "sy1"),
                (0, 1), (2, 3), tuple(range(4, 12)), (K1, K2, P1, P2, K3, K4, S1, S2),
                projected=True, fisheye=True),
    CameraModel(11, "RAD_TAN_THIN_PRISM_FISHEYE",
                ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0",
                 "s1", "s2", "s3"), (0, 1), (2, 3), tuple(range(4, 16))),
    CameraModel(12, "SIMPLE_DIVISION", ("f", "cx", "cy", "k"), (0,), (1, 2), (3,)),
    CameraModel(13, "DIVISION", ("fx", "fy", "cx", "cy", "k"), (0, 1), (2, 3), (4,)),
    CameraModel(14, "SIMPLE_FISHEYE", ("f", "cx", "cy"), (0,), (1, 2), projected=True,
                fisheye=True),
    CameraModel(15, "FISHEYE", ("fx", "fy", "cx", "cy"), (0, 1), (2, 3), projected=True,
                fisheye=True),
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
    """OpenCV's (k1, k2, p1, p2) of one parameter vector: zeros where the model has none;
    ValueError for a model whose distortion they cannot hold (fisheye, FULL_OPENCV)."""
    layout, params = _params(model, params)
    if not layout.opencv_compatible:
        raise ValueError(f"{model}'s distortion is not OpenCV's (k1, k2, p1, p2)")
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


# --- the fisheye map -------------------------------------------------------------------------

# Below this r2 the fisheye map's factors are their Taylor series: atan(r) / r would lose
# digits to the cancellation in its derivative (the series' next terms are below 1e-16).
_FISHEYE_SERIES_R2 = 1e-8


def _fisheye(u: np.ndarray, v: np.ndarray):
    """Normalized (u, v) to the equidistant projection (a, b) = (u, v) g, g = atan(r) / r;
    also g and h = g'(r) / r, which make its Jacobian g I + h (u, v)^T (u, v)."""
    r2 = u * u + v * v
    small = r2 < _FISHEYE_SERIES_R2
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.sqrt(r2)
        g = np.where(small, 1.0 - r2 / 3.0 + r2 * r2 / 5.0, np.arctan(r) / r)
        h = np.where(small, -2.0 / 3.0 + 0.8 * r2, (1.0 / (1.0 + r2) - g) / r2)
    return u * g, v * g, g, h


def _unfisheye(a: np.ndarray, b: np.ndarray):
    """The inverse of :func:`_fisheye`: (a, b) tan(t) / t, t = |(a, b)| the angle off the
    axis; NaN from 90 degrees on, where the ray has no point on the plane z = 1."""
    theta2 = a * a + b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        theta = np.sqrt(theta2)
        scale = np.where(theta2 < _FISHEYE_SERIES_R2, 1.0 + theta2 / 3.0,
                         np.tan(theta) / theta)
    scale = np.where(theta < 0.5 * np.pi, scale, np.nan)
    return a * scale, b * scale


# --- distortion on normalized (or fisheye) coordinates ---------------------------------------

def _coefficients(layout: CameraModel, params: np.ndarray) -> list:
    """The generic coefficients (K1, ..., S2), each a scalar or an (N,) array; None where
    the model has none (its terms are skipped, not computed with zeros)."""
    coeffs: list = [None] * 11
    for index, slot in zip(layout.distortion, layout.coefficient):
        coeffs[slot] = params[..., index]
    return coeffs


def _powers(r2: np.ndarray, coeffs: list, slots: tuple[int, ...]):
    """sum_j c_j r2^j (j from 1) over the present ``slots``, and its derivative in r2."""
    present = [j for j, slot in enumerate(slots) if coeffs[slot] is not None]
    value, derivative = 0.0, 0.0
    power = 1.0  # r2^j for the slot j (from 0)
    for j, slot in enumerate(slots[:present[-1] + 1] if present else ()):
        c = coeffs[slot]
        if c is not None:
            value = value + c * (power * r2)
            derivative = derivative + (j + 1) * c * power
        power = power * r2
    return value, derivative


def _radial(coeffs: list, r2: np.ndarray):
    """The radial factor s(r2), ds/dr2 and the denominator (1.0 without one)."""
    num, dnum = _powers(r2, coeffs, _NUMERATOR)
    if all(coeffs[slot] is None for slot in _DENOMINATOR):
        return 1.0 + num, dnum, 1.0
    den, dden = _powers(r2, coeffs, _DENOMINATOR)
    den = 1.0 + den
    scale = (1.0 + num) / den
    return scale, (dnum - scale * dden) / den, den


def _distort(layout: CameraModel, coeffs: list, a: np.ndarray, b: np.ndarray):
    if not layout.distortion:
        return a, b
    # P1 and P2 (and S1 and S2) come in pairs in every model
    p1, p2, s1, s2 = coeffs[P1], coeffs[P2], coeffs[S1], coeffs[S2]
    r2 = a * a + b * b
    scale, _, _ = _radial(coeffs, r2)
    ad, bd = a * scale, b * scale
    if p1 is not None:
        ab = a * b
        ad = ad + 2.0 * p1 * ab + p2 * (r2 + 2.0 * a * a)
        bd = bd + 2.0 * p2 * ab + p1 * (r2 + 2.0 * b * b)
    if s1 is not None:
        ad = ad + s1 * r2
        bd = bd + s2 * r2
    return ad, bd


def _distortion_jacobian(coeffs: list, a: np.ndarray, b: np.ndarray):
    """d(ad, bd)/d(a, b) as its four entries (d00, d01, d10, d11)."""
    p1, p2, s1, s2 = coeffs[P1], coeffs[P2], coeffs[S1], coeffs[S2]
    r2 = a * a + b * b
    scale, dscale, _ = _radial(coeffs, r2)
    dradial = 2.0 * dscale  # d scale / d(a, b) = dradial * (a, b)
    cross = dradial * a * b
    d00 = scale + dradial * a * a
    d11 = scale + dradial * b * b
    d01 = d10 = cross
    if p1 is not None:
        d00 = d00 + 2.0 * p1 * b + 6.0 * p2 * a
        d11 = d11 + 2.0 * p2 * a + 6.0 * p1 * b
        d01 = d01 + 2.0 * p1 * a + 2.0 * p2 * b
        d10 = d10 + 2.0 * p2 * b + 2.0 * p1 * a
    if s1 is not None:
        d00 = d00 + 2.0 * s1 * a
        d01 = d01 + 2.0 * s1 * b
        d10 = d10 + 2.0 * s2 * a
        d11 = d11 + 2.0 * s2 * b
    return d00, d01, d10, d11


def _coefficient_jacobians(layout: CameraModel, coeffs: list, a: np.ndarray, b: np.ndarray):
    """d(ad, bd)/d(coefficient) of each of the model's coefficients, in its distortion order."""
    r2 = a * a + b * b
    scale, _, den = _radial(coeffs, r2)
    out = []
    for slot in layout.coefficient:
        if slot in _NUMERATOR:
            w = r2 ** (_NUMERATOR.index(slot) + 1) / den
            out.append((a * w, b * w))
        elif slot in _DENOMINATOR:
            w = -scale * r2 ** (_DENOMINATOR.index(slot) + 1) / den
            out.append((a * w, b * w))
        elif slot == P1:
            out.append((2.0 * a * b, r2 + 2.0 * b * b))
        elif slot == P2:
            out.append((r2 + 2.0 * a * a, 2.0 * a * b))
        elif slot == S1:
            out.append((r2, 0.0))
        else:  # S2
            out.append((0.0, r2))
    return out


def _undistort(layout: CameraModel, coeffs: list, ud: np.ndarray, vd: np.ndarray):
    """Newton's method on distort(a, b) = (ud, vd), started at the distorted point."""
    u, v = ud.copy(), vd.copy()
    if not layout.distortion:
        return u, v
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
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
    a, b = u, v
    if layout.fisheye:
        a, b, g, h = _fisheye(u, v)
    coeffs = _coefficients(layout, params)
    ud, vd = _distort(layout, coeffs, a, b)
    fx, fy, cx, cy = _pinhole(layout, params)
    px, py = fx * ud + cx, fy * vd + cy
    if not jacobians:
        return px, py

    # d(ud, vd)/d(u, v): the distortion's Jacobian times the fisheye map's
    if layout.distortion:
        d00, d01, d10, d11 = _distortion_jacobian(coeffs, a, b)
    else:
        d00 = d11 = 1.0
        d01 = d10 = 0.0
    if layout.fisheye:
        huv = h * u * v
        f00, f01, f11 = g + h * u * u, huv, g + h * v * v
        d00, d01, d10, d11 = (d00 * f00 + d01 * f01, d00 * f01 + d01 * f11,
                              d10 * f00 + d11 * f01, d10 * f01 + d11 * f11)
    sx, sy = fx * inv_z, fy * inv_z
    if layout.distortion or layout.fisheye:
        # d(u, v)/d(x, y, z) = [[1, 0, -u], [0, 1, -v]] / z, folded in.
        J_point = ((sx * d00, sx * d01, -sx * (d00 * u + d01 * v)),
                   (sy * d10, sy * d11, -sy * (d10 * u + d11 * v)))
    else:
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
    for index, (du, dv) in zip(layout.distortion,
                               _coefficient_jacobians(layout, coeffs, a, b)):
        J_params[index] = (fx * du, fy * dv)
    return px, py, J_point, J_params


# --- public projection -----------------------------------------------------------------------

def normalized_to_pixel(model: str, params: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Normalized coordinates (N, 2) (x/z, y/z) to pixels (N, 2): fisheye map and distortion,
    then K."""
    layout, params = _params(model, params)
    uv = np.asarray(uv, dtype=np.float64)
    a, b = uv[:, 0], uv[:, 1]
    if layout.fisheye:
        a, b, _, _ = _fisheye(a, b)
    ud, vd = _distort(layout, _coefficients(layout, params), a, b)
    fx, fy, cx, cy = _pinhole(layout, params)
    return np.stack([fx * ud + cx, fy * vd + cy], axis=-1)


def pixel_to_normalized(model: str, params: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) to undistorted normalized coordinates (N, 2), the inverse of the above
    (NaN where there is none: a fisheye ray 90 degrees or more off the axis)."""
    layout, params = _params(model, params)
    xy = np.asarray(xy, dtype=np.float64)
    fx, fy, cx, cy = _pinhole(layout, params)
    ud, vd = (xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy
    u, v = _undistort(layout, _coefficients(layout, params), ud, vd)
    if layout.fisheye:
        u, v = _unfisheye(u, v)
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
