"""The lines a few strokes can follow on a mesh: feature edges (faces meeting at more than a crease
angle) chained into polylines and ranked by length, the outer silhouette per view (contour edges on
the outline of the mesh's projection), and strokes laid along them (``cover_with_strokes``: the
line init of a mesh sketch).
"""

from __future__ import annotations

import heapq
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


# The most pairs :func:`close_pairs` returns (about 100 MB of indices and distances), and the most
# candidate pairs it measures at once: a mesh whose line ends crowd beyond the first is refused with
# the settings that thin them out.
MAX_CLOSE_PAIRS = 4_000_000
CLOSE_PAIRS_CHUNK = 1_000_000


def close_pairs(a: np.ndarray, b: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair of points ``a[i]``, ``b[j]`` at most ``radius`` apart, as ``(i, j, distance)``
    (:func:`_close_chunks`), refused past :data:`MAX_CLOSE_PAIRS`."""
    found, kept = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))], 0
    for i, j, distance in _close_chunks(a, b, radius):
        found.append((i, j, distance))
        kept += len(i)
        if kept > MAX_CLOSE_PAIRS:
            raise Doodle4DError(
                f"The mesh's lines have more than {MAX_CLOSE_PAIRS:,} pairs of ends within the join gap "
                "of each other: lower mesh_sketch.join_gap or raise mesh_sketch.crease_deg."
            )
    i, j, distance = (np.concatenate(column) for column in zip(*found, strict=True))
    return i, j, distance


def near_any(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(len(a),) bool: whether some point of ``b`` lies within ``radius`` of each point of ``a``."""
    near = np.zeros(len(a), dtype=bool)
    for i, _, _ in _close_chunks(a, b, radius):
        near[i] = True
    return near


def _close_chunks(a: np.ndarray, b: np.ndarray, radius: float):
    """The pairs of points ``a[i]``, ``b[j]`` at most ``radius`` apart, as ``(i, j, distance)``
    chunks, found through a grid of cells at least ``radius`` wide (the 27 cells around a point
    hold all its near ones) and measured about :data:`CLOSE_PAIRS_CHUNK` candidates at a time,
    never as the (len(a), len(b)) array of all distances: a mesh of many parts has tens of
    thousands of line ends."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1, 3), np.asarray(b, dtype=np.float64).reshape(-1, 3)
    if not len(a) or not len(b):
        return
    low = np.minimum(a.min(0), b.min(0))
    span = float((np.maximum(a.max(0), b.max(0)) - low).max())
    cell = max(radius, span / 2**18, 1e-300)  # ≤ 2¹⁸ + 3 cells an axis: a cell's number fits int64
    size = int(span / cell) + 3
    numbers = _cell_numbers(np.floor((b - low) / cell).astype(np.int64) + 1, size)
    order = np.argsort(numbers, kind="stable")
    numbers = numbers[order]
    cells = np.floor((a - low) / cell).astype(np.int64) + 1
    offsets = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1])).reshape(3, -1).T  # (27, 3)
    near = np.stack([_cell_numbers(cells + offset, size) for offset in offsets])  # (27, len(a))
    firsts = np.searchsorted(numbers, near, "left")
    counts = np.searchsorted(numbers, near, "right") - firsts
    starts = np.unique(
        np.searchsorted(np.cumsum(counts.sum(0)), np.arange(1, counts.sum() + 1, CLOSE_PAIRS_CHUNK))
    ).tolist()  # chunks of points with about CLOSE_PAIRS_CHUNK candidates each
    for start, stop in zip(starts, [*starts[1:], len(a)][: len(starts)], strict=True):
        index = np.arange(start, stop)
        for first, count in zip(firsts[:, start:stop], counts[:, start:stop], strict=True):
            i = np.repeat(index, count)
            within = np.arange(len(i)) - np.repeat(np.cumsum(count) - count, count)
            j = order[np.repeat(first, count) + within]
            distance = np.linalg.norm(a[i] - b[j], axis=1)
            keep = distance <= radius
            yield i[keep], j[keep], distance[keep]


def _cell_numbers(cells: np.ndarray, size: int) -> np.ndarray:
    return (cells[:, 0] * size + cells[:, 1]) * size + cells[:, 2]


# join_polylines looks for pairs of ends within gap / 2**JOIN_BANDS first, then within twice that,
# and so on up to the gap, among the ends still open: most ends are joined at short range, so the
# far pairs of ends that are joined already are never looked at.
JOIN_BANDS = 10


def join_polylines(polylines: Sequence[np.ndarray], gap: float) -> list[np.ndarray]:
    """Polylines whose ends lie within ``gap`` of each other joined into one (nearest ends
    first, reversing as needed): a mesh's silhouette comes in pieces where its contour zigzags.

    Greedy: the nearest two ends of different polylines are joined, the joined line goes to the
    end of the list, again until no two ends are within ``gap``; of equally near pairs, the first
    in list order (an end's key: twice its line's place in the list, plus one for a line's last
    point; the pair of least keys, the lesser first). An end never moves (a joined line's ends are
    its parts' far ends), so the pairs are found by distance bands (:data:`JOIN_BANDS`,
    :func:`close_pairs`) among the ends still open and taken from a heap, a pair whose line has
    moved in the list put back under its new keys: memory and time grow with the near pairs of
    open ends, not with the square of the ends (a mesh of 3,000 parts has 72,000)."""
    lines = [np.asarray(p, dtype=np.float64) for p in polylines if len(p) >= 2]
    if len(lines) < 2:
        return lines
    join = _Joins(lines)
    for band in range(JOIN_BANDS, -1, -1):
        join.within(gap / 2**band)
    order = np.argsort(join.rank, kind="stable")
    return [join.slots[k] for k in order if join.slots[k] is not None]


class _Joins:
    """The state of :func:`join_polylines`: the lines (``slots``, None once joined into another),
    their places in the list (``rank``) and their ends (``ends``, two a line at first)."""

    def __init__(self, lines: list[np.ndarray]) -> None:
        self.slots: list[np.ndarray | None] = list(lines)
        self.ends = np.stack([np.stack([p[0], p[-1]]) for p in lines]).reshape(-1, 3)  # (2L, 3)
        self.slot_of = np.repeat(np.arange(len(lines)), 2).tolist()  # an open end's line
        self.last = [0, 1] * len(lines)  # 1 where an open end is its line's last point
        self.open_end = np.ones(len(self.ends), dtype=bool)
        self.other_end = (np.arange(len(self.ends)) ^ 1).tolist()  # its line's other open end
        self.rank = list(range(len(lines)))  # a line's place in the list: a joined line goes last
        self.next_rank = len(lines)

    def keys(self, i: int, j: int) -> tuple[tuple[int, int], int, int]:
        ki = 2 * self.rank[self.slot_of[i]] + self.last[i]
        kj = 2 * self.rank[self.slot_of[j]] + self.last[j]
        return ((ki, kj), i, j) if ki < kj else ((kj, ki), j, i)

    def within(self, radius: float) -> None:
        """Join, nearest first, every pair of open ends of different lines within ``radius``."""
        open_ends = np.flatnonzero(self.open_end)
        first, second, distance = close_pairs(self.ends[open_ends], self.ends[open_ends], radius)
        first, second = open_ends[first], open_ends[second]
        mine = first < second
        pairs = zip(distance[mine].tolist(), first[mine].tolist(), second[mine].tolist(), strict=True)
        heap = [(d, *self.keys(i, j)) for d, i, j in pairs]
        heapq.heapify(heap)
        while heap:
            d, pair_keys, i, j = heapq.heappop(heap)
            if not (self.open_end[i] and self.open_end[j]) or self.slot_of[i] == self.slot_of[j]:
                continue
            now, row, col = self.keys(i, j)
            if now != pair_keys:  # a line of the pair went to the end of the list
                heapq.heappush(heap, (d, now, row, col))
                continue
            self.join(i, j)

    def join(self, i: int, j: int) -> None:
        """The line ending at ``i`` and the one starting at ``j`` (each turned as needed) as one,
        in the first one's slot, last in the list."""
        keep, drop = self.slot_of[i], self.slot_of[j]
        a, b = self.slots[keep], self.slots[drop]
        assert a is not None and b is not None
        a = a if self.last[i] else a[::-1]  # a ends where it meets b
        b = b if not self.last[j] else b[::-1]  # b starts there
        far_a, far_b = self.other_end[i], self.other_end[j]
        self.slots[keep], self.slots[drop] = np.concatenate([a, b]), None
        self.rank[keep], self.next_rank = self.next_rank, self.next_rank + 1
        self.open_end[i] = self.open_end[j] = False
        self.other_end[far_a], self.other_end[far_b] = far_b, far_a
        self.slot_of[far_b] = keep
        self.last[far_a], self.last[far_b] = 0, 1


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
