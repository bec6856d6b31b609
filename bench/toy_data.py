"""The toy priors' closed world, drawn by the product itself: objects sketched by the mesh path,
rendered by the product's rasterizer from Stage I's views, and moved by four motions seen through
Stage II's two orthographic cameras.

Objects: the five meshes of ``../shared/meshes/`` (Y-up OBJ, read with the axes ``--mesh`` uses,
so they stand upright) and five shapes made here with trimesh. Each object is sketched by
``core.optim.pipeline.generate`` (the ``--mesh`` run) with a few seeds and stroke counts; the
strokes are kept in the unit frame Stage I draws in (centred, bounding sphere of radius 0.35).

Images (:func:`view_images`): each sketch from the four side views and the top view, turned by a
few degrees of azimuth and elevation, at the product's stroke width (a fraction of the height),
rendered at ``RENDER`` pixels and reduced to ``SIZE`` the way Stage I hands its views to a model
(bilinear), captioned with the view-prompt template: "A front view of a teapot".

Clips (:func:`motion_clips`): ``FRAMES`` frames of each sketch under each motion of
:data:`MOTIONS`, through :func:`core.geometry.cameras.motion_cameras` (Stage II's front and
side cameras, framed on the static sketch), captioned "a teapot turning left". Their strokes are
coloured by depth, as Stage II draws them for this prior (``depth_colour``,
:func:`core.render.raster.render_depth_colour`): in a uniform orthographic line drawing a sketch
turning left gives the same frames as its depth-mirrored twin turning right, and colour is what
tells the two apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from doodle4d.core.config.requests import Stage2Settings, build_requests
from doodle4d.core.config.settings import CameraSettings, RasterSettings
from doodle4d.core.geometry.cameras import canonical_cameras, motion_cameras
from doodle4d.core.geometry.unit_frame import MeshFrame
from doodle4d.core.optim.pipeline import generate
from doodle4d.core.render.raster import render, render_depth_colour

SHARED_MESHES = Path(__file__).resolve().parents[2] / "shared" / "meshes"
SHARED = ("teapot", "suzanne", "beetle", "fandisk", "cheburashka")
SHAPES = ("cube", "cone", "torus", "sphere", "cylinder")
OBJECTS = (*SHARED, *SHAPES)
IMAGE_VIEWS = ("front", "right", "back", "left", "top")
SIZE = 64  # what the toy models see
RENDER = 128  # what the product renders before it resizes to the model's size
FRAMES = 8
VIEW_PROMPT = "A {view} view of a {name}"
MOTION_PROMPT = "a {name} {motion}"


@dataclass(frozen=True)
class Motion:
    """A rigid motion of the sketch about its centre over frames s = k / (K − 1) ∈ [0, 1]:
    ``turn`` degrees about z (counter-clockwise seen from above), ``sway`` degrees about the
    front-back axis y, ``lift`` metres along z (in the unit frame, radius 0.35), each times
    its profile of s."""

    name: str
    definition: str

    def transform(self, s: float) -> tuple[float, float, float]:
        """(turn°, sway°, lift) at s."""
        if self.name == "turning left":
            return 90.0 * s, 0.0, 0.0
        if self.name == "turning right":
            return -90.0 * s, 0.0, 0.0
        if self.name == "jumping":
            return 0.0, 0.0, 0.2 * math.sin(math.pi * s)
        if self.name == "swaying":
            return 0.0, 25.0 * math.sin(2 * math.pi * s), 0.0
        raise ValueError(self.name)


MOTIONS = (
    Motion(
        "turning left", "90° about the vertical z axis, counter-clockwise seen from above, at a steady rate"
    ),
    Motion("turning right", "90° about the vertical z axis, clockwise seen from above, at a steady rate"),
    Motion("jumping", "up and down along z: lift 0.2·sin(πs) of a sketch 0.7 across, no turn"),
    Motion("swaying", "rocking about the front-back (y) axis: 25°·sin(2πs), one full sway"),
)


def shape_meshes(folder: Path) -> dict[str, Path]:
    """The five shapes as Z-up STL files (so ``--mesh`` reads them as they are made)."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    made = {
        "cube": trimesh.creation.box(),
        "cone": trimesh.creation.cone(radius=0.8, height=1.6, sections=48),
        "torus": trimesh.creation.torus(major_radius=1.0, minor_radius=0.3),
        "sphere": trimesh.creation.icosphere(subdivisions=3),
        "cylinder": trimesh.creation.cylinder(radius=0.35, height=2.0, sections=48),
    }
    paths = {}
    for name, mesh in made.items():
        paths[name] = folder / f"{name}.stl"
        mesh.export(paths[name])
    return paths


UNSEEN = ("chair", "mug")  # meshes outside the toy world: neither prior saw them, nor their names


def unseen_meshes(folder: Path) -> dict[str, Path]:
    """Two Z-up STL meshes the priors never saw: a chair (a seat on four legs, a back) and a mug
    (a cylinder with a handle)."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    seat = trimesh.creation.box((1.0, 1.0, 0.12), trimesh.transformations.translation_matrix((0, 0, 0.5)))
    back = trimesh.creation.box((1.0, 0.12, 0.9), trimesh.transformations.translation_matrix((0, 0.44, 1.0)))
    legs = [
        trimesh.creation.box((0.1, 0.1, 0.5), trimesh.transformations.translation_matrix((x, y, 0.22)))
        for x in (-0.42, 0.42)
        for y in (-0.42, 0.42)
    ]
    body = trimesh.creation.cylinder(radius=0.5, height=1.1, sections=48)
    handle = trimesh.creation.torus(major_radius=0.3, minor_radius=0.07)
    handle.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (1, 0, 0)))
    handle.apply_translation((0.62, 0.0, 0.0))
    made = {
        "chair": trimesh.util.concatenate([seat, back, *legs]),
        "mug": trimesh.util.concatenate([body, handle]),
    }
    paths = {}
    for name, mesh in made.items():
        paths[name] = folder / f"{name}.stl"
        mesh.export(paths[name])
    return paths


def mesh_paths(folder: Path) -> dict[str, Path]:
    return {**{name: SHARED_MESHES / f"{name}.obj" for name in SHARED}, **shape_meshes(folder)}


def sketch_mesh(path: Path, strokes: int, seed: int, iterations: int | None = None) -> np.ndarray:
    """The mesh path's sketch of ``path`` (what ``--mesh FILE --mesh-strokes N --seed S`` draws),
    in the unit frame Stage I draws in: (N, 4, 3) float32."""
    values = {"mesh_strokes": strokes, "seed": seed}
    if iterations is not None:
        values["mesh_iterations"] = iterations
    request, _ = build_requests(values, mesh=str(path))
    document, _ = generate(request)
    frame = MeshFrame.recorded(document.settings)
    return frame.to_unit(document.control_points).astype(np.float32)


def rotation(axis: str, degrees: float) -> torch.Tensor:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    if axis == "z":
        return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    if axis == "y":
        return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def reduce(images: torch.Tensor, size: int = SIZE) -> torch.Tensor:
    """(B, 3, H, W) → (B, size, size) grey in [0, 1], as Stage I hands its views to a model."""
    return reduce_rgb(images, size).mean(1)


def reduce_rgb(images: torch.Tensor, size: int = SIZE) -> torch.Tensor:
    """(B, 3, H, W) → (B, 3, size, size) in [0, 1], as Stage II hands its frames to a model."""
    return F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False)


@torch.no_grad()
def view_images(
    points: np.ndarray, jitter: int, generator: torch.Generator
) -> tuple[torch.Tensor, list[str]]:
    """``jitter`` renders of every view of :data:`IMAGE_VIEWS` of one sketch (N, 4, 3), each
    turned by up to ±8° of azimuth and ±6° of elevation: (J·5, SIZE, SIZE) and the view names."""
    cameras = canonical_cameras(IMAGE_VIEWS, CameraSettings(width=RENDER, height=RENDER))
    base = torch.as_tensor(points)
    out, names = [], []
    for _ in range(jitter):
        azimuth = float(torch.empty(()).uniform_(-8, 8, generator=generator))
        elevation = float(torch.empty(()).uniform_(-6, 6, generator=generator))
        turn = rotation("x", elevation) @ rotation("z", azimuth)
        moved = base @ turn.T
        out.append(reduce(render(moved, cameras, RasterSettings()).rgb()))
        names += list(IMAGE_VIEWS)
    return torch.cat(out), names


def moved(points: torch.Tensor, motion: Motion, frames: int = FRAMES) -> torch.Tensor:
    """The sketch (N, 4, 3) under ``motion``, about its centre: (K, N, 4, 3)."""
    centre = points.reshape(-1, 3).mean(0)
    out = []
    for k in range(frames):
        turn, sway, lift = motion.transform(k / (frames - 1))
        matrix = rotation("y", sway) @ rotation("z", turn)
        out.append((points - centre) @ matrix.T + centre + torch.tensor([0.0, 0.0, lift]))
    return torch.stack(out)


def stage2_settings(frames: int = FRAMES) -> Stage2Settings:
    return Stage2Settings(
        num_frames=frames, camera=CameraSettings(width=RENDER, height=RENDER, orthographic=True)
    )


@torch.no_grad()
def motion_clips(points: np.ndarray, frames: int = FRAMES) -> dict[str, torch.Tensor]:
    """Each motion's front and side clips of one sketch, coloured by depth:
    name → (2, K, 3, SIZE, SIZE), front first."""
    static = torch.as_tensor(points)
    cameras = motion_cameras(static, stage2_settings(frames))
    clips = {}
    for motion in MOTIONS:
        images = render_depth_colour(moved(static, motion, frames), cameras, static, RasterSettings())
        clips[motion.name] = reduce_rgb(images).reshape(2, frames, 3, SIZE, SIZE)
    return clips


def sketch_clips(points: np.ndarray, turns: int, generator: torch.Generator):
    """(motion index, clip) for each motion of the sketch as it is and ``turns − 1`` copies turned
    by up to ±8° about z."""
    for turn in range(turns):
        azimuth = float(torch.empty(()).uniform_(-8, 8, generator=generator)) if turn else 0.0
        turned = (torch.as_tensor(points) @ rotation("z", azimuth).T).numpy()
        yield from enumerate(motion_clips(turned).values())


def reclip(data: dict, turns: int, seed: int = 0) -> dict:
    """``data`` with its clips made again from its sketches (after :data:`MOTIONS` or the clips'
    drawing changed): (C, 2, K, 3, S, S) uint8."""
    generator = torch.Generator().manual_seed(seed)
    clips, objects, motions = [], [], []
    for sketch in data["sketches"]:
        for motion_index, clip in sketch_clips(sketch["points"], turns, generator):
            clips.append(clip)
            objects.append(data["objects"].index(sketch["object"]))
            motions.append(motion_index)
    clips = (torch.stack(clips) * 255).round().to(torch.uint8)
    return {
        **data,
        "clips": clips,
        "clip_objects": torch.tensor(objects),
        "clip_motions": torch.tensor(motions),
    }


def build(
    folder: Path,
    seeds: range,
    strokes: tuple[int, ...],
    jitter: int,
    iterations: int | None = None,
    objects: tuple[str, ...] = OBJECTS,
    save_as: str = "data",
    log=print,
) -> dict:
    """Sketch every object with the mesh-path ``seeds`` × ``strokes`` counts and render its
    images (``jitter`` turns of each view) and clips (the static sketch and ``jitter // 3`` turned
    by up to ±8°); returns (and saves to ``folder/SAVE_AS.pt``) the uint8 tensors and their labels."""
    paths = mesh_paths(folder / "meshes")
    generator = torch.Generator().manual_seed(seeds.start)
    images, image_objects, image_views, sketches = [], [], [], []
    for index, name in enumerate(objects):
        for seed in seeds:
            for count in strokes:
                points = sketch_mesh(paths[name], count, seed, iterations)
                sketches.append({"object": name, "seed": seed, "strokes": count, "points": points})
                views, names = view_images(points, jitter, generator)
                images.append(views)
                image_objects += [index] * len(names)
                image_views += names
                # Two draws that once turned the clips' sketches, kept so the images' jitter stays
                # what the shipped image prior was trained on; the clips come after, from their own seed.
                torch.empty(jitter // 3).uniform_(-8, 8, generator=generator)
        log(f"{name}: {len(seeds) * len(strokes)} sketches")
    data = {
        "objects": list(objects),
        "motions": [m.name for m in MOTIONS],
        "views": list(IMAGE_VIEWS),
        "images": (torch.cat(images) * 255).round().to(torch.uint8),
        "image_objects": torch.tensor(image_objects),
        "image_views": torch.tensor([IMAGE_VIEWS.index(v) for v in image_views]),
        "sketches": sketches,
    }
    data = reclip(data, 1 + jitter // 3, seed=seeds.start)  # clips (C, 2, K, 3, S, S), their labels
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(data, folder / f"{save_as}.pt")
    return data
