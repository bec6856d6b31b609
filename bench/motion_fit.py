"""How a sketch moves, read from its frames (K, N, 4, 3): the best similarity transform of the first
frame onto each (turn, sway, tip, lift, scale, and what it leaves unexplained), whether that is the
prompted motion, and whether it reaches the goals of a motion a user sees. NumPy only, so Blender's
own Python (the panel's tests) reads motions with it as the benchmark does."""

from __future__ import annotations

import math

import numpy as np


def similarity(rest: np.ndarray, frame: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (uniform scale s, rotation R, translation t) that best takes the points
    ``rest`` (P, 3) onto ``frame`` (P, 3) in least squares (Umeyama 1991): s R rest + t ≈ frame."""
    mean_rest, mean_frame = rest.mean(0), frame.mean(0)
    a, b = rest - mean_rest, frame - mean_frame
    u, d, vt = np.linalg.svd(b.T @ a / len(a))
    flip = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        flip[2, 2] = -1
    r = u @ flip @ vt
    variance = float((a**2).sum() / len(a))
    s = float(np.trace(np.diag(d) @ flip) / variance) if variance > 0 else 1.0
    return s, r, mean_frame - s * r @ mean_rest


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """The axis times the angle (radians) of a rotation matrix (3, 3)."""
    angle = math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1) / 2)))
    if angle < 1e-9:
        return np.zeros(3)
    if math.pi - angle < 1e-6:  # a half turn: the axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(r) + 1) / 2, 0, None))
        return axis * angle
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return axis * angle


def fit_motion(frames: np.ndarray) -> dict:
    """A similarity reading of frames (K, N, 4, 3): per frame the best rotation, uniform scale and
    translation taking frame 0 onto it (:func:`similarity`), read as the turn about z (degrees,
    counter-clockwise seen from above positive), the sway about y and the tip about x (the
    rotation vector's components, degrees), the lift of the centre along z (in radii of the first
    frame) and the scale; ``unexplained``: the share of the motion the fits leave, √(Σ_k ‖p_k −
    fit_k(p_0)‖² / Σ_k ‖p_k − p_0‖²) (0 for a rigid motion with a uniform scale, 1 when the fits
    explain nothing); and the first step's share of the motion (``first_step``: the mean
    control-point move from frame 0 to 1 over the mean move between neighbouring frames; 1 for an
    even motion, up to K − 1 for a sketch that jumps to a new pose at frame 1 and stays there)."""
    points = np.asarray(frames, dtype=np.float64).reshape(len(frames), -1, 3)
    rest = points[0]
    centres = points.mean(1)
    radius = float(np.linalg.norm(rest - centres[0], axis=1).max()) or 1.0
    turn, sway, tip, scale = [], [], [], []
    residual = moved = 0.0
    for frame in points:
        s, r, t = similarity(rest, frame)
        x, y, z = np.degrees(rotation_vector(r))
        turn.append(float(z))
        sway.append(float(y))
        tip.append(float(x))
        scale.append(s)
        residual += float(((frame - (s * rest @ r.T + t)) ** 2).sum())
        moved += float(((frame - rest) ** 2).sum())
    lift = [float(c[2] - centres[0][2]) / radius for c in centres]
    steps = np.linalg.norm(points[1:] - points[:-1], axis=-1).mean(1)  # (K − 1,)
    return {
        "turn_deg": round(turn[-1], 2),
        "turn_max_deg": round(max(turn, key=abs), 2),
        "sway_max_deg": round(max(sway, key=abs), 2),
        "tip_max_deg": round(max(tip, key=abs), 2),
        "first_step": round(float(steps[0] / steps.mean()) if steps.mean() > 0 else 1.0, 2),
        "lift_range": round(float(max(lift) - min(lift)), 4),
        "scale_min": round(min(scale), 4),
        "scale_max": round(max(scale), 4),
        "unexplained": round(math.sqrt(residual / moved) if moved > 0 else 0.0, 4),
        "turn_curve": [round(v, 2) for v in turn],
        "lift_curve": [round(v, 4) for v in lift],
    }


def motion_ok(motion: str, fit: dict) -> bool:
    """Whether a fit shows the prompted motion: the turn's sign for turning, and for jumping a
    lift (in radii) larger than the largest turn, sway or tip (in radians, the arc at the radius)."""
    if motion == "turning left":
        return fit["turn_deg"] > 0
    if motion == "turning right":
        return fit["turn_deg"] < 0
    tip = abs(fit.get("tip_max_deg", 0.0))
    rotation = max(abs(fit["turn_max_deg"]), abs(fit["sway_max_deg"]), tip) * math.pi / 180
    if motion == "jumping":
        return fit["lift_range"] > rotation
    if motion == "swaying":
        return abs(fit["sway_max_deg"]) * math.pi / 180 > max(
            fit["lift_range"], max(abs(fit["turn_max_deg"]), tip) * math.pi / 180
        )
    raise ValueError(motion)


# The goals of a motion a user sees (what the training clips show: turns of 90°, a sway of 25°, a
# jump of about half a radius), per run: the prompted kind and at least this much of it.
MIN_TURN_DEG = 45.0
MIN_SWAY_DEG = 12.0
MIN_LIFT = 0.3  # sketch radii
MAX_JUMP_TURN_DEG = 10.0
SCALE_BOUNDS = (0.85, 1.15)  # every frame's similarity scale
MAX_UNEXPLAINED = 0.5  # the share of a rigid motion the similarity fits may leave


def motion_goals(motion: str, fit: dict) -> dict:
    """Pass/fail of a fit against the goals: ``reaches`` (the prompted kind, :func:`motion_ok`, and
    its amplitude:
    a turn of at least :data:`MIN_TURN_DEG` the prompted way at the last frame, a sway of at least
    :data:`MIN_SWAY_DEG` at its peak, a lift of at least :data:`MIN_LIFT` radii with no turn over
    :data:`MAX_JUMP_TURN_DEG`), ``scale_ok`` (every frame's scale within :data:`SCALE_BOUNDS`) and
    ``rigid_ok`` (the unexplained share at most :data:`MAX_UNEXPLAINED`)."""
    if motion == "turning left":
        reaches = fit["turn_deg"] >= MIN_TURN_DEG
    elif motion == "turning right":
        reaches = fit["turn_deg"] <= -MIN_TURN_DEG
    elif motion == "swaying":
        reaches = abs(fit["sway_max_deg"]) >= MIN_SWAY_DEG
    elif motion == "jumping":
        reaches = fit["lift_range"] >= MIN_LIFT and abs(fit["turn_max_deg"]) < MAX_JUMP_TURN_DEG
    else:
        raise ValueError(motion)
    reaches = reaches and motion_ok(motion, fit)  # the prompted kind first, then its amplitude
    low, high = SCALE_BOUNDS
    return {
        "reaches": bool(reaches),
        "scale_ok": bool(low <= fit["scale_min"] and fit["scale_max"] <= high),
        "rigid_ok": bool(fit["unexplained"] <= MAX_UNEXPLAINED),
    }
