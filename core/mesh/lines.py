"""The lines a few strokes can follow on a mesh: feature edges (faces meeting at more than a crease
angle) chained into polylines and ranked by length, the outer silhouette per view (contour edges on
the outline of the mesh's projection), and strokes laid along them (``cover_with_strokes``: the
line init of a mesh sketch).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import Doodle4DError


def feature_edges(mesh, crease_deg: float = 30.0) -> np.ndarray:
    """(E, 2, 3) segments: edges whose faces meet at more than ``crease_deg``, and open boundaries."""
    sharp = mesh.face_adjacency_edges[mesh.face_adjacency_angles > np.radians(crease_deg)]
    counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    boundary = mesh.edges_unique[counts == 1]
    edges = np.concatenate([sharp, boundary]).reshape(-1, 2)
    return mesh.vertices[edges]


def _sorted_pairs(pairs: np.ndarray) -> np.ndarray:
    pairs = np.sort(np.asarray(pairs, dtype=np.int64).reshape(-1, 2), axis=1)
    return np.unique(pairs, axis=0) if len(pairs) else pairs


def chains(pairs: np.ndarray) -> list[np.ndarray]:
    """Edges (E, 2) of vertex ids joined into chains of vertex ids: a chain runs through vertices
    that two of the edges share and ends where one edge or three or more meet; closed loops too."""
    pairs = _sorted_pairs(pairs)
    neighbours: dict[int, list[int]] = {}
    for a, b in pairs.tolist():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    used: set[tuple[int, int]] = set()
    out: list[np.ndarray] = []

    def walk(start: int, nxt: int) -> list[int]:
        path, prev, here = [start], start, nxt
        used.add((min(start, nxt), max(start, nxt)))
        while True:
            path.append(here)
            if len(neighbours[here]) != 2 or here == start:
                return path
            first, second = neighbours[here]
            step = second if first == prev else first
            key = (min(here, step), max(here, step))
            if key in used:
                return path
            used.add(key)
            prev, here = here, step

    ends = [v for v, n in neighbours.items() if len(n) != 2]
    for v in ends:
        for n in neighbours[v]:
            if (min(v, n), max(v, n)) not in used:
                out.append(np.array(walk(v, n)))
    for v in neighbours:  # what is left are closed loops
        for n in neighbours[v]:
            if (min(v, n), max(v, n)) not in used:
                out.append(np.array(walk(v, n)))
    return out


def join_polylines(polylines: Sequence[np.ndarray], gap: float) -> list[np.ndarray]:
    """Polylines whose ends lie within ``gap`` of each other joined into one (nearest ends
    first, reversing as needed): a mesh's silhouette comes in pieces where its contour zigzags.

    Greedy: the nearest two ends of different polylines are joined, the joined line goes to the
    end of the list, again until no two ends are within ``gap``; of equally near pairs, the first
    in list order. The distances between ends are computed once and updated for each joined line
    (a few hundred silhouette pieces: milliseconds instead of seconds)."""
    lines = [np.asarray(p, dtype=np.float64) for p in polylines if len(p) >= 2]
    if len(lines) < 2:
        return lines
    ends = np.stack([np.stack([p[0], p[-1]]) for p in lines]).reshape(-1, 3)  # (2L, 3)
    d = np.linalg.norm(ends[:, None] - ends[None], axis=-1)  # (2L, 2L)
    owner = np.repeat(np.arange(len(lines)), 2)
    d[owner[:, None] == owner[None]] = np.inf
    rank = np.arange(len(lines))  # a slot's place in the list: a joined line goes last
    slots: list[np.ndarray | None] = list(lines)
    row_least = d.min(1)  # (2L,) kept up to date, so a join costs O(L), not a scan of all of d
    while True:
        i, j = _nearest_ends(d, row_least, rank)
        if not d[i, j] <= gap:
            break
        a, b = slots[i // 2], slots[j // 2]
        assert a is not None and b is not None
        a = a if i % 2 == 1 else a[::-1]  # a ends where it meets b
        b = b if j % 2 == 0 else b[::-1]  # b starts there
        joined, keep, drop = np.concatenate([a, b]), i // 2, j // 2
        slots[keep], slots[drop] = joined, None
        rank[keep] = rank.max() + 1
        changed = np.array([2 * keep, 2 * keep + 1, 2 * drop, 2 * drop + 1])
        # Rows whose least distance was to a changed end: it may have gone, so they are rescanned.
        stale = (d[:, changed] == row_least[:, None]).any(1) & np.isfinite(row_least)
        d[2 * drop : 2 * drop + 2] = d[:, 2 * drop : 2 * drop + 2] = np.inf
        ends[2 * keep], ends[2 * keep + 1] = joined[0], joined[-1]
        new = np.linalg.norm(ends[2 * keep : 2 * keep + 2, None] - ends[None], axis=-1)  # (2, 2L)
        alive = np.repeat([s is not None for s in slots], 2)
        new[:, ~alive] = np.inf
        new[:, 2 * keep : 2 * keep + 2] = np.inf
        d[2 * keep : 2 * keep + 2], d[:, 2 * keep : 2 * keep + 2] = new, new.T
        row_least = np.minimum(row_least, d[:, changed].min(1))
        stale[changed] = True
        row_least[stale] = d[stale].min(1)
    order = np.argsort(rank, kind="stable")
    return [slots[k] for k in order if slots[k] is not None]


def _nearest_ends(d: np.ndarray, row_least: np.ndarray, rank: np.ndarray) -> tuple[int, int]:
    """The pair (i, j) of ends at the least distance (``row_least``: each row's least), the first
    in list order (by ``rank`` of their slots, then start before end) among equals."""
    least = row_least.min()
    if not np.isfinite(least):
        return 0, 0
    rows = np.flatnonzero(row_least == least)
    row = rows[np.argmin(2 * rank[rows // 2] + rows % 2)]
    cols = np.flatnonzero(d[row] == least)
    return int(row), int(cols[np.argmin(2 * rank[cols // 2] + cols % 2)])


def polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def feature_lines(mesh, crease_deg: float = 40.0, count: int = 24, min_length: float = 0.05):
    """The ``count`` strongest feature lines as vertex-id chains: chains of edges whose faces meet
    at more than ``crease_deg`` (plus open boundaries, scored as right angles), at least
    ``min_length`` × the bounding-box diagonal long, ranked by Σ edge length × crease angle."""
    angles = mesh.face_adjacency_angles
    sharp = angles > np.radians(crease_deg)
    pairs = [mesh.face_adjacency_edges[sharp]]
    sharp_edges = np.sort(mesh.face_adjacency_edges[sharp], 1).tolist()
    weights = {tuple(e): a for e, a in zip(sharp_edges, angles[sharp], strict=True)}
    counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
    boundary = mesh.edges_unique[counts == 1]
    pairs.append(boundary)
    weights.update({tuple(e): np.pi / 2 for e in np.sort(boundary, 1).tolist()})
    diagonal = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    scored = []
    for chain in chains(np.concatenate(pairs)):
        points = mesh.vertices[chain]
        length = polyline_length(points)
        if length < min_length * diagonal:
            continue
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keys = [tuple(sorted(e)) for e in zip(chain[:-1].tolist(), chain[1:].tolist(), strict=True)]
        scored.append((float(sum(s * weights.get(k, 0.0) for s, k in zip(steps, keys, strict=True))), chain))
    scored.sort(key=lambda item: -item[0])
    return [chain for _, chain in scored[:count]]


def contour_pairs(mesh, eye: np.ndarray) -> np.ndarray:
    """(E, 2) vertex ids of the edges between a face that faces ``eye`` and one that faces away."""
    centres = mesh.triangles_center
    facing = np.einsum("fi,fi->f", mesh.face_normals, centres - eye[None]) < 0  # (F,)
    pairs = mesh.face_adjacency
    flips = facing[pairs[:, 0]] != facing[pairs[:, 1]]
    return mesh.face_adjacency_edges[flips]


def projection_mask(mesh, cameras) -> np.ndarray:
    """(V, H, W) bool: the pixels each view's projection of the mesh covers (Pillow fills the
    projected triangles)."""
    from PIL import Image, ImageDraw

    height, width = cameras.settings.height, cameras.settings.width
    pixels, depth = cameras.project(torch.as_tensor(mesh.vertices, dtype=torch.float64))
    masks = []
    for view in range(len(cameras)):
        image = Image.new("1", (width, height), 0)
        draw = ImageDraw.Draw(image)
        uv = pixels[view].numpy()
        in_front = (depth[view].numpy() > cameras.settings.near)[mesh.faces].all(1)
        for corners in uv[mesh.faces[in_front]].reshape(-1, 6).tolist():  # x0, y0, x1, y1, x2, y2
            draw.polygon(corners, fill=1, outline=1)
        masks.append(np.asarray(image, dtype=bool))
    return np.stack(masks)


def outline(mask: np.ndarray) -> np.ndarray:
    """The boundary pixels of (V, H, W) masks: covered pixels with an uncovered 4-neighbour (or at
    the image border)."""
    padded = np.pad(mask, ((0, 0), (1, 1), (1, 1)), constant_values=False)
    inner = padded[:, :-2, 1:-1] & padded[:, 2:, 1:-1] & padded[:, 1:-1, :-2] & padded[:, 1:-1, 2:]
    return mask & ~inner


def _near(image: np.ndarray, uv: np.ndarray, radius: int) -> np.ndarray:
    """Whether each pixel position (P, 2) lies within ``radius`` px (square) of a True pixel."""
    grown = F.max_pool2d(torch.from_numpy(image[None].astype(np.float32)), 2 * radius + 1, 1, radius)[0]
    h, w = image.shape
    u = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 1)
    return grown.numpy()[v, u] > 0


def outline_pairs(mesh, cameras, masks: np.ndarray | None = None, radius: int = 2) -> list[np.ndarray]:
    """Per view, (E, 2) vertex ids of the silhouette edges on the outer outline: contour edges
    whose ends and middle project within ``radius`` px of the outline of the mesh's projection.
    Interior contours (hidden behind the mesh, or in front of it) are left out."""
    masks = projection_mask(mesh, cameras) if masks is None else masks
    edges = outline(masks)
    out = []
    for view, eye in enumerate(cameras.eye.double().numpy()):
        pairs = contour_pairs(mesh, eye)
        if len(pairs) == 0:
            out.append(pairs.reshape(0, 2))
            continue
        a, b = mesh.vertices[pairs[:, 0]], mesh.vertices[pairs[:, 1]]
        keep = np.ones(len(pairs), dtype=bool)
        for point in (a, b, (a + b) / 2):
            uv, _ = cameras.project(torch.as_tensor(point, dtype=torch.float64))
            keep &= _near(edges[view], uv[view].numpy(), radius)
        out.append(pairs[keep])
    return out


def segments_as_strokes(segments: np.ndarray) -> np.ndarray:
    """Straight cubic Béziers along segments: control points at 0, ⅓, ⅔, 1. (E, 4, 3)."""
    a, b = segments[:, 0], segments[:, 1]
    return np.stack([a, a + (b - a) / 3, a + 2 * (b - a) / 3, b], axis=1)


def interpolating_cubic(q: np.ndarray) -> np.ndarray:
    """(..., 4, 3) Bézier control points of the cubic through q0..q3 (..., 4, 3) at t = 0, ⅓, ⅔, 1."""
    q0, q1, q2, q3 = q[..., 0, :], q[..., 1, :], q[..., 2, :], q[..., 3, :]
    a = 27 * q1 - 8 * q0 - q3  # 12 P1 + 6 P2
    b = 27 * q2 - q0 - 8 * q3  # 6 P1 + 12 P2
    p1, p2 = (12 * a - 6 * b) / 108, (12 * b - 6 * a) / 108
    return np.stack([q0, p1, p2, q3], axis=-2)


def _at_arc(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s`` along a polyline."""
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return np.stack([np.interp(s, cumulative, points[:, k]) for k in range(3)], axis=-1)


def cover_with_strokes(polylines: Sequence[np.ndarray], n: int) -> np.ndarray:
    """(n, 4, 3) cubic strokes along ``polylines``: each polyline gets a share of the n strokes
    in proportion to its length (largest remainders), and is cut into that many pieces of equal
    arc length, each drawn by the cubic through its points at 0, ⅓, ⅔ and 1 of the piece. Left
    over strokes (more strokes than lines to share) split the longest pieces again."""
    lines = [np.asarray(p, dtype=np.float64) for p in polylines if len(p) >= 2]
    lengths = np.array([polyline_length(p) for p in lines])
    if not len(lines) or lengths.sum() <= 0:
        raise Doodle4DError("The mesh has no silhouette or feature lines to start strokes on.")
    share = n * lengths / lengths.sum()
    counts = np.floor(share).astype(int)
    for i in np.argsort(-(share - counts))[: n - counts.sum()]:
        counts[i] += 1
    pieces = []
    for line, length, k in zip(lines, lengths, counts, strict=True):
        for j in range(k):
            s = length * (j + np.array([0.0, 1 / 3, 2 / 3, 1.0])) / k
            pieces.append(_at_arc(line, s))
    return interpolating_cubic(np.stack(pieces)).astype(np.float32)
