"""The numbers of a bake, without bpy: a sketch's motion split into the object's own transform
and a per-point deformation, and each channel's keys thinned to those a tolerance needs.

numpy only (every Blender ships it), so it runs in a stock Blender, in the headless batch and in a
plain test alike; ``objects`` writes what it computes into F-curves.

*Rig.* Stage II moves a sketch by a similarity transform about its centre per frame plus a local
per-point displacement. A document keeps only the absolute frames, so each frame is decomposed
again: the least-squares similarity (Umeyama: rotation, uniform scale, translation) from the static
strokes, centred on their mean (the pivot), to the frame's strokes. The object's origin sits at the
pivot, its location, rotation (Euler XYZ, continuous across frames) and scale carry that transform,
and the spline points, expressed relative to it, carry only what is left: the deformation.

*Keys.* Each channel (one F-curve: an object transform component, or one coordinate of one spline
point's co or handle) is sampled at the K frame times. A channel that stays within the tolerance of
one value gets no keys; any other gets keys where a greedy pass puts them: the first and last
sample, then the sample of largest error until every sample is within the tolerance, the error
measured on the curve Blender draws through those keys. That curve is replicated here (to about
1e-6 of the values; the tests hold it against Blender's own ``FCurve.evaluate``): Bézier keys with
auto-clamped handles and the F-curve's *Auto Handle Smoothing* set to None (the classic rule: each
handle's slope is the mean of the two neighbouring secants, flattened at extremes and at the ends,
clamped so that it never overshoots a neighbour), and the segment between two keys is the cubic
Bézier Blender evaluates (x(u) = frame solved for u). A looping motion gets a closing key one frame
step after the last (the first frame's values) and a Cycles modifier, whose handles Blender makes
continuous across the wrap; so does the replica.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_KEY_TOLERANCE = 1e-3  # × the static sketch's bounding-box diagonal
MODES = ("RIG", "POINTS")
# Share of the tolerance each object channel may use: what they miss, the points take up, so these
# only keep a rigid motion's points free of keys (0.43 + 0.3 + 0.1 of the tolerance at most).
LOCATION_SHARE, ROTATION_SHARE, SCALE_SHARE = 0.25, 0.1, 0.1
MIN_SCALE = 1e-6
_HANDLE = 2.5614  # Blender's calchandleNurb_intern: the handle length factor of auto handles
_NEWTON_STEPS = 12
SPLINE_PROPS = ("co", "handle_left", "handle_right")
TRANSFORM_PATHS = ("location", "rotation_euler", "scale")


# --- the sketch's size and motion settings ---------------------------------------------------------


def sketch_size(control_points) -> float:
    """The diagonal of the strokes' bounding box (all control points)."""
    points = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return 0.0
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def motion_loops(settings: dict[str, Any] | None) -> bool:
    """Whether a document's motion loops (``settings["motion"]["stage2"]["loop"]`` is True)."""
    motion = (settings or {}).get("motion")
    stage2 = motion.get("stage2") if isinstance(motion, dict) else None
    return isinstance(stage2, dict) and stage2.get("loop") is True


# --- rotations -------------------------------------------------------------------------------------


def euler_xyz_matrices(euler) -> np.ndarray:
    """(…, 3, 3) rotation matrices of Euler XYZ angles (…, 3), Blender's convention: X first,
    then Y, then Z (R = Rz · Ry · Rx)."""
    euler = np.asarray(euler, dtype=np.float64)
    cx, cy, cz = np.cos(euler[..., 0]), np.cos(euler[..., 1]), np.cos(euler[..., 2])
    sx, sy, sz = np.sin(euler[..., 0]), np.sin(euler[..., 1]), np.sin(euler[..., 2])
    rows = [
        [cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz],
        [cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz],
        [-sy, sx * cy, cx * cy],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def _euler_candidates(matrix: np.ndarray) -> list[np.ndarray]:
    """The two Euler XYZ triples of a rotation matrix (one in gimbal lock)."""
    cy = math.hypot(matrix[0, 0], matrix[1, 0])
    if cy > 16 * np.finfo(np.float32).eps:
        first = np.array(
            [
                math.atan2(matrix[2, 1], matrix[2, 2]),
                math.atan2(-matrix[2, 0], cy),
                math.atan2(matrix[1, 0], matrix[0, 0]),
            ]
        )
        second = np.array(
            [
                math.atan2(-matrix[2, 1], -matrix[2, 2]),
                math.atan2(-matrix[2, 0], -cy),
                math.atan2(-matrix[1, 0], -matrix[0, 0]),
            ]
        )
        return [first, second]
    return [np.array([math.atan2(-matrix[1, 2], matrix[1, 1]), math.atan2(-matrix[2, 0], cy), 0.0])]


def continuous_euler(matrices) -> np.ndarray:
    """(K, 3) Euler XYZ angles of (K, 3, 3) rotations, each frame's the one nearest the frame
    before (the first nearest zero): whole turns added per axis and the equivalent triple
    (x + π, π − y, z + π) considered, so the F-curves never jump by 2π or flip."""
    out = []
    previous = np.zeros(3)
    for matrix in np.asarray(matrices, dtype=np.float64):
        best, distance = None, math.inf
        for candidate in _euler_candidates(matrix):
            near = candidate + 2 * np.pi * np.round((previous - candidate) / (2 * np.pi))
            gap = float(np.abs(near - previous).sum())
            if gap < distance:
                best, distance = near, gap
        out.append(best)
        previous = best
    return np.array(out).reshape(-1, 3)


def rotation_angle(matrices) -> np.ndarray:
    """The angle (radians) of each rotation matrix (…, 3, 3)."""
    trace = np.trace(np.asarray(matrices, dtype=np.float64), axis1=-2, axis2=-1)
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


# --- the similarity fit ------------------------------------------------------------------------------


@dataclass
class Rig:
    """A motion split into the object's transform and the points' deformation.

    ``centre`` (3,): the pivot, the mean of the static control points (the object's origin at rest).
    ``location`` (K, 3), ``euler`` (K, 3), ``scale`` (K,): the object's transform per frame, such that
    world = location + scale · R(euler) · local; at rest location = centre, euler = 0, scale = 1.
    """

    centre: np.ndarray
    location: np.ndarray
    euler: np.ndarray
    scale: np.ndarray

    def channels(self) -> np.ndarray:
        """(9, K): location x, y, z, rotation_euler x, y, z, scale x, y, z (uniform)."""
        return np.concatenate([self.location.T, self.euler.T, np.repeat(self.scale[None], 3, axis=0)])

    @staticmethod
    def rest_channels(centre) -> np.ndarray:
        """(9,): the rest transform's channel values (the origin at the centre, no turn, scale 1)."""
        return np.concatenate([np.asarray(centre, dtype=np.float64), np.zeros(3), np.ones(3)])


def fit_similarities(static, frames) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarity per frame from the static strokes (N, 4, 3) to each frame (K, N, 4, 3)
    (Umeyama 1991): returns the centre c (3,), rotations R (K, 3, 3), scales s (K,) and locations
    t (K, 3) minimising Σ ‖t + s R (p − c) − q‖² over the control points p → q. With every point
    weighed alike, t is the frame's centroid."""
    static = np.asarray(static, dtype=np.float64).reshape(-1, 3)
    frames = np.asarray(frames, dtype=np.float64)
    moved = frames.reshape(len(frames), -1, 3)
    centre = static.mean(axis=0)
    x = static - centre  # (P, 3)
    locations = moved.mean(axis=1)  # (K, 3)
    y = moved - locations[:, None]  # (K, P, 3)
    variance = float((x * x).sum(axis=1).mean())
    if variance <= 0.0:  # one point: nothing turns or scales
        eye = np.repeat(np.eye(3)[None], len(frames), axis=0)
        return centre, eye, np.ones(len(frames)), locations
    covariance = np.einsum("kpi,pj->kij", y, x) / len(x)  # (K, 3, 3)
    u, d, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    sign[sign == 0] = 1.0
    correction = np.ones((len(frames), 3))
    correction[:, 2] = sign
    rotations = np.einsum("kij,kj,kjl->kil", u, correction, vt)
    scales = (d * correction).sum(axis=1) / variance
    return centre, rotations, np.maximum(scales, MIN_SCALE), locations


def fit_rig(static, frames) -> Rig:
    """The object's transform per frame (:class:`Rig`), from :func:`fit_similarities`."""
    centre, rotations, scales, locations = fit_similarities(static, frames)
    return Rig(centre=centre, location=locations, euler=continuous_euler(rotations), scale=scales)


def transform_tolerances(tolerance: float, static) -> np.ndarray:
    """(9,) tolerances of the object's channels for a bake within ``tolerance`` (scene units) of
    the points: a location error moves every point by as much, a turn or scale error the farthest
    point (at radius r from the centre) by r times as much; each gets its share of the tolerance."""
    points = np.asarray(static, dtype=np.float64).reshape(-1, 3)
    radius = float(np.linalg.norm(points - points.mean(axis=0), axis=1).max()) if len(points) else 0.0
    per_radian = tolerance / radius if radius > 0 else tolerance
    return np.array(
        [LOCATION_SHARE * tolerance] * 3 + [ROTATION_SHARE * per_radian] * 3 + [SCALE_SHARE * per_radian] * 3
    )


def local_points(frames, channels) -> np.ndarray:
    """(K, N, 4, 3): each frame's control points in the object's space, undoing the transform
    whose channel values (9, K) (as :meth:`Rig.channels`, or as Blender evaluates the F-curves)
    are given: local = R(euler)ᵀ (q − location) / scale, per axis of scale."""
    frames = np.asarray(frames, dtype=np.float64)
    channels = np.asarray(channels, dtype=np.float64)
    location, euler, scale = channels[0:3].T, channels[3:6].T, channels[6:9].T  # (K, 3) each
    rotations = euler_xyz_matrices(euler)  # (K, 3, 3)
    shifted = frames - location[:, None, None, :]
    turned = np.einsum("kji,knpj->knpi", rotations, shifted)  # Rᵀ (q − t)
    safe = np.where(np.abs(scale) < MIN_SCALE, MIN_SCALE, scale)
    return turned / safe[:, None, None, :]


def world_points(local, channels) -> np.ndarray:
    """The inverse of :func:`local_points`: location + R(euler) · (scale ∘ local)."""
    local = np.asarray(local, dtype=np.float64)
    channels = np.asarray(channels, dtype=np.float64)
    location, euler, scale = channels[0:3].T, channels[3:6].T, channels[6:9].T
    rotations = euler_xyz_matrices(euler)
    scaled = local * scale[:, None, None, :]
    return np.einsum("kij,knpj->knpi", rotations, scaled) + location[:, None, None, :]


def apply_matrix(matrix, points) -> np.ndarray:
    """Points (…, 3) through a 4 × 4 affine matrix (rows, as ``list(obj.matrix_world)`` gives)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


# --- spline point channels ---------------------------------------------------------------------------


def spline_channels(strokes) -> np.ndarray:
    """(…, N, 18): the values a stroke's F-curves hold, per spline point (first, last), per property
    (co, handle_left, handle_right), x, y, z: P0, 2 P0 − P1, P1; P3, P2, 2 P3 − P2 (the mapping of
    :func:`strokes.spline_point_values`, for arrays)."""
    strokes = np.asarray(strokes, dtype=np.float64)
    p0, p1, p2, p3 = (strokes[..., j, :] for j in range(4))
    parts = [p0, 2 * p0 - p1, p1, p3, p2, 2 * p3 - p2]
    return np.concatenate(parts, axis=-1)


def strokes_of_channels(values) -> np.ndarray:
    """The strokes (…, N, 4, 3) back from their channel values (…, N, 18) (co and inner handles)."""
    values = np.asarray(values, dtype=np.float64)
    p0, p1 = values[..., 0:3], values[..., 6:9]
    p2, p3 = values[..., 12:15], values[..., 9:12]
    return np.stack([p0, p1, p2, p3], axis=-2)


def spline_channel_paths(count: int) -> list[tuple[str, int]]:
    """(data path, array index) of the 18 · count spline point channels, in :func:`spline_channels`'
    order."""
    return [
        (f"splines[{i}].bezier_points[{b}].{prop}", axis)
        for i in range(count)
        for b in range(2)
        for prop in SPLINE_PROPS
        for axis in range(3)
    ]


# --- Blender's auto-clamped Bézier F-curve ------------------------------------------------------------


def _handles(x1, y1, x2, y2, x3, y3, interior):
    """Handles (h1x, h1y, h2x, h2y) of auto-clamped keys (x2, y2) between neighbours (x1, y1) and
    (x3, y3), as Blender's ``calchandleNurb_intern`` makes them for an F-curve whose auto handle
    smoothing is None; ``interior`` marks keys with two real neighbours (the clamp applies), the
    others are ends, flattened (ease in and out) as ``BKE_fcurve_handles_recalc`` does."""
    la, lb = x2 - x1, x3 - x2
    la = np.where(la == 0, 1.0, la)
    lb = np.where(lb == 0, 1.0, lb)
    slope = (y3 - y2) / lb + (y2 - y1) / la  # tvec's y; its x is 2
    length = 2.0 * _HANDLE
    la_c, lb_c = np.minimum(la, 5.0 * lb), np.minimum(lb, 5.0 * la)
    h1x, h2x = x2 - 2.0 * la_c / length, x2 + 2.0 * lb_c / length
    h1y, h2y = y2 - slope * la_c / length, y2 + slope * lb_c / length
    d1, d2 = y1 - y2, y3 - y2
    extreme = ((d1 <= 0) & (d2 <= 0)) | ((d1 >= 0) & (d2 >= 0))
    left = np.where(d1 <= 0, y1 > h1y, y1 < h1y) & ~extreme
    right = np.where(d1 <= 0, y3 < h2y, y3 > h2y) & ~extreme
    h1y = np.where(left, y1, h1y)
    h2y = np.where(right, y3, h2y)
    h1dx, h2dx = h1x - x2, x2 - h2x
    with np.errstate(divide="ignore", invalid="ignore"):
        h2y_aligned = y2 + ((y2 - h1y) / h1dx) * h2dx
        h1y_aligned = y2 + ((y2 - h2y) / h2dx) * h1dx
    h2y = np.where(left, h2y_aligned, h2y)
    h1y = np.where(~left & right, h1y_aligned, h1y)
    flat = extreme | ~interior
    return h1x, np.where(flat, y2, h1y), h2x, np.where(flat, y2, h2y)


def _bezier_segment(x0, y0, x1, y1, x2, y2, x3, y3, at):
    """y of the segment's Bézier at frame ``at``: x(u) = at solved by Newton's method (x is
    monotone: the handles stay inside the segment), then y(u)."""
    span = np.where(x3 - x0 == 0, 1.0, x3 - x0)
    u = np.clip((at - x0) / span, 0.0, 1.0)
    for _ in range(_NEWTON_STEPS):
        s = 1.0 - u
        x = s * s * s * x0 + 3 * s * s * u * x1 + 3 * s * u * u * x2 + u * u * u * x3
        dx = 3 * (s * s * (x1 - x0) + 2 * s * u * (x2 - x1) + u * u * (x3 - x2))
        step = (x - at) / np.where(dx == 0, 1.0, dx)
        u = np.clip(u - step, 0.0, 1.0)
        if np.abs(step).max(initial=0.0) < 1e-13:
            break
    s = 1.0 - u
    return s * s * s * y0 + 3 * s * s * u * y1 + 3 * s * u * u * y2 + u * u * u * y3


def _neighbours(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per sample: the last key at or before it, the first at or after, the last key strictly before
    and the first strictly after (−1 / S where there is none)."""
    count = mask.shape[1]
    index = np.arange(count)
    at_or_before = np.maximum.accumulate(np.where(mask, index, -1), axis=1)
    at_or_after = np.minimum.accumulate(np.where(mask, index, count)[:, ::-1], axis=1)[:, ::-1]
    before = np.concatenate([np.full((len(mask), 1), -1), at_or_before[:, :-1]], axis=1)
    after = np.concatenate([at_or_after[:, 1:], np.full((len(mask), 1), count)], axis=1)
    return at_or_before, at_or_after, before, after


def _key_handles(times, values, rows, keys, before, after, cyclic: bool):
    """Handles (h1x, h1y, h2x, h2y) of the keys ``keys`` of channels ``rows``, from their
    neighbouring keys (``before`` / ``after``: :func:`_neighbours`' strictly-before and -after)."""
    count = len(times)
    period = times[-1] - times[0]
    prev_k, next_k = before[rows, keys], after[rows, keys]
    x2, y2 = times[keys], values[rows, keys]
    x1, y1 = times[np.clip(prev_k, 0, count - 1)], values[rows, np.clip(prev_k, 0, count - 1)]
    x3, y3 = times[np.clip(next_k, 0, count - 1)], values[rows, np.clip(next_k, 0, count - 1)]
    first, last = prev_k < 0, next_k >= count
    if cyclic:  # the neighbours across the wrap: the key before the last, the key after the first
        wrap_before, wrap_after = before[rows, count - 1], after[rows, 0]
        x1 = np.where(first, times[wrap_before] - period, x1)
        y1 = np.where(first, values[rows, wrap_before], y1)
        x3 = np.where(last, times[wrap_after] + period, x3)
        y3 = np.where(last, values[rows, wrap_after], y3)
        interior = np.ones(len(keys), dtype=bool)
    else:  # ends: the missing neighbour mirrored, then flat
        x1, y1 = np.where(first, 2 * x2 - x3, x1), np.where(first, 2 * y2 - y3, y1)
        x3, y3 = np.where(last, 2 * x2 - x1, x3), np.where(last, 2 * y2 - y1, y3)
        interior = ~first & ~last
    return _handles(x1, y1, x2, y2, x3, y3, interior)


def _masked_curve(
    times: np.ndarray,
    values: np.ndarray,
    mask: np.ndarray,
    cyclic: bool,
    only: np.ndarray | None = None,
    neighbours: tuple | None = None,
) -> np.ndarray:
    """(C, S): each channel's F-curve, keyed at its ``mask``'s samples (the first and last always),
    evaluated at every sample time (with ``only``, (C, S), at those samples alone: the others hold
    their values). ``neighbours``: :func:`_neighbours` of ``mask``, when already known."""
    at_or_before, at_or_after, before, after = neighbours or _neighbours(mask)
    out = values.copy()
    r, j = np.nonzero(~mask if only is None else ~mask & only)  # between keys: on their segment
    left, right = at_or_before[r, j], at_or_after[r, j]
    _, _, h2x, h2y = _key_handles(times, values, r, left, before, after, cyclic)
    h1x, h1y, _, _ = _key_handles(times, values, r, right, before, after, cyclic)
    out[r, j] = _bezier_segment(
        times[left], values[r, left], h2x, h2y, h1x, h1y, times[right], values[r, right], times[j]
    )
    return out


def evaluate_keys(key_times, key_values, at, cyclic: bool = False) -> np.ndarray:
    """One F-curve of auto-clamped Bézier keys (smoothing None) evaluated at frames ``at``, as
    Blender evaluates it: constant before the first key and after the last, or, with ``cyclic``
    (a Cycles modifier), repeating every (last − first) frames."""
    kx = np.asarray(key_times, dtype=np.float64)
    ky = np.asarray(key_values, dtype=np.float64)
    at = np.asarray(at, dtype=np.float64)
    if len(kx) == 1:
        return np.full(at.shape, ky[0])
    period = kx[-1] - kx[0]
    if cyclic:
        at = kx[0] + np.mod(at - kx[0], period)
    at = np.clip(at, kx[0], kx[-1])
    count = len(kx)
    mask = np.ones((1, count), dtype=bool)
    _, _, before, after = _neighbours(mask)
    keys, rows = np.arange(count), np.zeros(count, dtype=int)
    h1x, h1y, h2x, h2y = _key_handles(kx, ky[None], rows, keys, before, after, cyclic)
    right = np.clip(np.searchsorted(kx, at, side="right"), 1, count - 1)
    left = right - 1
    return _bezier_segment(
        kx[left], ky[left], h2x[left], h2y[left], h1x[right], h1y[right], kx[right], ky[right], at
    )


# --- key reduction -----------------------------------------------------------------------------------


@dataclass
class KeyPlan:
    """Where each channel gets keys.

    ``times`` (S,): the sample frames (with a looping motion, S = K + 1: the closing sample one
    frame step after the last, holding the first's values). ``values`` (C, S): the channels' values
    there, rounded to float32 as Blender stores them. ``mask`` (C, S): the keyed samples of each
    channel (none for a constant one). ``constant`` (C,): the channels that get no keys, holding
    ``constant_value`` (C,) instead. ``cyclic``: the F-curves get a Cycles modifier.
    """

    times: np.ndarray
    values: np.ndarray
    mask: np.ndarray
    constant: np.ndarray
    constant_value: np.ndarray
    cyclic: bool

    @property
    def key_count(self) -> int:
        return int(self.mask.sum())

    def keys(self, channel: int) -> tuple[np.ndarray, np.ndarray]:
        """(frames, values) of one channel's keys."""
        keyed = self.mask[channel]
        return self.times[keyed], self.values[channel, keyed]

    def curve(self) -> np.ndarray:
        """(C, S): what every channel's F-curve (or constant) evaluates to at the sample frames."""
        out = _masked_curve(self.times, self.values, self.mask | self.constant[:, None], self.cyclic)
        return np.where(self.constant[:, None], self.constant_value[:, None], out)


def sample_times(count: int, start_frame: int, frame_step: int, loop: bool) -> np.ndarray:
    """The frames a motion's K samples are keyed at: start + k · step, and with ``loop`` the closing
    sample at start + K · step."""
    total = count + 1 if loop else count
    return np.array([start_frame + k * frame_step for k in range(total)], dtype=np.float64)


def reduce_keys(times, values, tolerance, cyclic: bool = False, rest=None) -> KeyPlan:
    """Keys for each channel's samples ``values`` (C, K) at ``times`` (K,; with ``cyclic`` K + 1,
    the last sample closing the loop, which this sets to the first's values), within ``tolerance``
    (scalar or (C,), in the channel's units) at every sample.

    A channel within the tolerance of its ``rest`` value (C,) at every sample (else of the middle
    of its range) is constant: no keys. Any other starts with its first and last samples keyed and
    gets, one at a time, a key at the sample of largest error, until none is off by more than the
    tolerance. A tolerance of 0 keys every sample of every channel.
    """
    times = np.asarray(times, dtype=np.float64)
    values = np.atleast_2d(np.asarray(values, dtype=np.float64)).astype(np.float32).astype(np.float64)
    if cyclic:
        values[:, -1] = values[:, 0]
    count, samples = values.shape
    tol = np.broadcast_to(np.asarray(tolerance, dtype=np.float64), (count,)).copy()
    mask = np.zeros((count, samples), dtype=bool)
    constant = np.zeros(count, dtype=bool)
    if samples < 2 or count == 0:
        return KeyPlan(times, values, mask | (samples > 0), constant, values[:, 0].copy(), cyclic)
    exact = tol <= 0
    mask[exact] = True
    rest = values[:, 0] if rest is None else np.asarray(rest, dtype=np.float64)
    rest = np.broadcast_to(rest, (count,)).astype(np.float32).astype(np.float64)
    near_rest = ~exact & (np.abs(values - rest[:, None]).max(axis=1) <= tol)
    middle = (0.5 * (values.max(axis=1) + values.min(axis=1))).astype(np.float32).astype(np.float64)
    near_middle = ~exact & ~near_rest & (np.abs(values - middle[:, None]).max(axis=1) <= tol)
    constant = near_rest | near_middle
    constant_value = np.where(near_rest, rest, np.where(near_middle, middle, values[:, 0]))
    active = np.flatnonzero(~exact & ~constant)
    mask[active, 0] = mask[active, -1] = True
    keyed, own = mask[active], values[active]  # the channels still at work, compact
    error = np.abs(_masked_curve(times, own, keyed, cyclic) - own)
    index = np.arange(samples)
    while len(active):
        worst = error.argmax(axis=1)
        over = error[np.arange(len(active)), worst] > tol[active]
        mask[active[~over]] = keyed[~over]
        active, keyed, own, error, worst = active[over], keyed[over], own[over], error[over], worst[over]
        if not len(active):
            break
        rows = np.arange(len(active))
        keyed[rows, worst] = True
        # A key changes its own handles and its neighbours': the curve changes from the key two
        # before it to the key two after (across the wrap, when it is next to an end, everywhere).
        neighbours = _neighbours(keyed)
        _, _, before, after = neighbours
        lo = before[rows, np.maximum(before[rows, worst], 0)]
        hi = after[rows, np.minimum(after[rows, worst], samples - 1)]
        if cyclic:
            near_end = (before[rows, worst] == 0) | (after[rows, worst] == samples - 1)
            lo, hi = np.where(near_end, -1, lo), np.where(near_end, samples, hi)
        region = (index > lo[:, None]) & (index < hi[:, None])
        curve = _masked_curve(times, own, keyed, cyclic, region, neighbours)
        error = np.where(region, np.abs(curve - own), error)
        error[rows, worst] = 0.0
    return KeyPlan(times, values, mask, constant, constant_value, cyclic)
