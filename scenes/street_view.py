"""Street-level views of the static world, for the memory bank.

A forward-looking pinhole camera on a capture car (no other vehicles, no light states):
each pixel below the horizon is cast onto the ground plane and coloured by the world
raster's surface class, with distance haze; pixels above the horizon are sky. Curves,
junctions, stop lines and crosswalks tens of metres ahead are visible, as in a
street-view panorama's forward crop.

Appearance drift (capture time differs from drive time): a per-image colour gain, tint and
sky shift drawn from a seed and the rounded capture pose, so a pose renders the same way
every time for one seed, and `drift` scales how far captures stray from the nominal look.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np

from cluster import IN_PROCESS, WorkerOptions, map_tasks
from memory_bank.bank import Imperfections, MemoryBank, encode_views
from memory_bank.numbers import check_number
from roads import LaneGraph
from roads.networks import resolve_network
from roads.roadmap import RoadMap
from scenes.observation import colourise
from scenes.world import world_raster

RENDERER_VERSION = "street_view_v1"
SKY_COLOUR = np.array([150.0, 185.0, 225.0])
HAZE_COLOUR = np.array([190.0, 200.0, 210.0])


@dataclasses.dataclass(frozen=True)
class StreetViewConfig:
    """Camera of the capture car.

    size: H = W pixels; fov_deg: horizontal (= vertical) field of view; height_m: camera
    height; pitch_deg: downward tilt; forward_m: camera ahead of the rear axle; max_range_m:
    ground farther than this is haze; drift: appearance-drift strength (0 = none, 1 = strong);
    seed: seeds the drift.
    """

    size: int = 64
    fov_deg: float = 60.0
    height_m: float = 3.0
    pitch_deg: float = 10.0
    forward_m: float = 1.5
    max_range_m: float = 100.0
    drift: float = 0.0
    seed: int = 0
    world_resolution_m: float = 0.25

    def __post_init__(self) -> None:
        check_number("street view size", self.size, low=8, integer=True)
        check_number("street view fov_deg", self.fov_deg, low=10.0, high=170.0)
        check_number("street view height_m", self.height_m, low=0.0, low_open=True)
        for name in ("pitch_deg", "forward_m", "world_resolution_m", "max_range_m"):
            check_number(f"street view {name}", getattr(self, name))
        check_number("drift", self.drift, low=0.0)


def ground_rays(config: StreetViewConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel ground hits of the camera.

    Returns (xy float64 [H, W, 2]: ego-frame ground point of each pixel (rear axle origin),
    distance float64 [H, W]: ground distance from the camera (inf above the horizon),
    sky float64 [H, W]: 0 at the horizon .. 1 at the top, for the sky gradient).
    """
    n = config.size
    focal = (n / 2) / np.tan(np.deg2rad(config.fov_deg) / 2)
    u = (np.arange(n) + 0.5 - n / 2) / focal  # right
    v = (np.arange(n) + 0.5 - n / 2) / focal  # down
    uu, vv = np.meshgrid(u, v)  # [H, W]
    pitch = np.deg2rad(config.pitch_deg)
    # Camera axes in the ego frame (x forward, y left, z up).
    forward = np.array([np.cos(pitch), 0.0, -np.sin(pitch)])
    right = np.array([0.0, -1.0, 0.0])
    down = np.array([-np.sin(pitch), 0.0, -np.cos(pitch)])
    rays = forward + uu[..., None] * right + vv[..., None] * down
    with np.errstate(divide="ignore"):
        t = np.where(rays[..., 2] < -1e-9, config.height_m / -rays[..., 2], np.inf)
    ground = rays[..., :2] * np.where(np.isfinite(t), t, 0.0)[..., None]
    ground[..., 0] += config.forward_m
    distance = np.where(
        np.isfinite(t),
        np.linalg.norm(rays[..., :2] * np.where(np.isfinite(t), t, 0.0)[..., None], axis=-1),
        np.inf,
    )
    elevation = rays[..., 2] / np.linalg.norm(rays, axis=-1)
    sky = np.clip(elevation / max(np.sin(np.deg2rad(config.fov_deg) / 2), 1e-6), 0.0, 1.0)
    return ground, distance, sky


def _drift(config: StreetViewConfig, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-image colour gain [n, 3] and offset [n, 3] from the seed and the rounded pose."""
    n = len(poses)
    if config.drift == 0:
        return np.ones((n, 3)), np.zeros((n, 3))
    gain = np.empty((n, 3))
    offset = np.empty((n, 3))
    cells = np.round(poses[:, :2]).astype(np.int64)
    for i in range(n):
        rng = np.random.default_rng(
            [config.seed, int(cells[i, 0]) & 0xFFFFFFFF, int(cells[i, 1]) & 0xFFFFFFFF]
        )
        brightness = 1.0 + config.drift * rng.normal(0.0, 0.25)
        gain[i] = np.clip(brightness * (1.0 + config.drift * rng.normal(0.0, 0.08, 3)), 0.2, 2.0)
        offset[i] = config.drift * rng.normal(0.0, 12.0, 3)
    return gain, offset


def make_renderer(
    graph: object = None, network_path: str | os.PathLike | None = None, **options: object
):
    """Street-view renderer for `memory_bank.MemoryBank.build`.

    graph: the bank's LaneGraph (unused: the world comes from the network file, which
    holds junctions and crossings that a lane graph does not); network_path: the SUMO
    network; options: `StreetViewConfig` fields (size, fov_deg, drift, seed, ...).
    Returns render(poses float64 [n, 3] map-frame x, y (m), yaw (rad)) -> uint8 [n, H, W, 3].
    """
    del graph
    if network_path is None:
        raise ValueError("make_renderer needs network_path, the SUMO .net.xml of the bank's map")
    config = StreetViewConfig(**options)
    roadmap = RoadMap.from_sumo(network_path)
    world = world_raster(roadmap, config.world_resolution_m)
    ground, distance, sky = ground_rays(config)
    below = np.isfinite(distance)
    haze = 0.8 * np.clip(distance / config.max_range_m, 0.0, 1.0) ** 2
    haze = np.where(below, haze, 1.0)[..., None]
    ground_flat = ground.reshape(-1, 2)
    sky_rgb = (
        SKY_COLOUR * (1.0 - 0.35 * sky[..., None]) + np.array([0.0, 0.0, 20.0]) * sky[..., None]
    )

    def render(poses: np.ndarray) -> np.ndarray:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3 or not np.isfinite(poses).all():
            raise ValueError(f"poses must be finite float [n, 3] (x, y, yaw), got {poses.shape}")
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        x = poses[:, 0, None] + c[:, None] * ground_flat[:, 0] - s[:, None] * ground_flat[:, 1]
        y = poses[:, 1, None] + s[:, None] * ground_flat[:, 0] + c[:, None] * ground_flat[:, 1]
        xy = np.stack([x, y], axis=-1).reshape(len(poses), config.size, config.size, 2)
        surface = colourise(world.lookup(xy), xy).astype(np.float64)
        image = surface * (1.0 - haze) + HAZE_COLOUR * haze
        image = np.where(below[..., None], image, sky_rgb)
        gain, offset = _drift(config, poses)
        image = image * gain[:, None, None, :] + offset[:, None, None, :]
        return np.clip(np.round(image), 0, 255).astype(np.uint8)

    render.name = (
        f"{RENDERER_VERSION}(size={config.size},fov={config.fov_deg},drift={config.drift})"
    )
    return render


__all__ = ["RENDERER_VERSION", "StreetViewConfig", "ground_rays", "make_renderer"]


def build_bank(
    network: str | os.PathLike,
    out: str | os.PathLike,
    *,
    spacing: float = 5.0,
    size: int = 64,
    drift: float = 0.1,
    dim: int | None = None,
    dtype: str = "float32",
    batch_size: int = 256,
    imperfections: Imperfections | None = None,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
    workers: WorkerOptions = IN_PROCESS,
):
    """The street-view memory bank of a network (`python -m scenes build-bank`): a view
    rendered at every node (every `spacing` m along every lane), encoded by the frozen
    random-feature encoder (`dim`: its width, default 768), written to `out` (resumable).

    network: "berlin" or a .net.xml path. imperfections: `memory_bank.bank.Imperfections`
    (default none). workers: render and encode the batches on Ray workers
    (`cluster.WorkerOptions`; each worker builds the renderer and encoder once); the bank's
    bytes do not depend on the worker count. Returns the opened `memory_bank.MemoryBank`.
    """
    from scenes.encoder import make_encoder  # JAX: see _views_of

    path, name = resolve_network(network)
    graph = LaneGraph.from_sumo(path)
    render = make_renderer(graph, path, size=size, drift=drift, seed=seed)
    encode = make_encoder() if dim is None else make_encoder(dim=dim)
    run_batches = None
    if workers.uses_ray:
        spec = _ViewSpec(str(path), size, drift, seed, dim)
        run_batches = functools.partial(_run_on_workers, spec, workers, progress)
    return MemoryBank.build(
        graph,
        encode,
        render,
        spacing=spacing,
        batch_size=batch_size,
        dtype=dtype,
        imperfections=imperfections if imperfections is not None else Imperfections(),
        encoder_name=encode.name,
        renderer_name=render.name,
        map_name=name,
        network=str(network),
        directory=out,
        overwrite=overwrite,
        progress=progress,
        run_batches=run_batches,
    )


@dataclasses.dataclass(frozen=True)
class _ViewSpec:
    """What a worker needs to rebuild `build_bank`'s renderer and encoder."""

    network_path: str
    size: int
    drift: float
    seed: int
    dim: int | None


@functools.lru_cache(maxsize=2)
def _views_of(spec: _ViewSpec):
    """(render, encode) of a spec, built once per worker process."""
    # The encoder is JAX, ~4-10 s of import (python -X importtime, load ~7) that rendering
    # (scenes.render, the camera, eval.demo's import of this module) does not need.
    from scenes.encoder import make_encoder

    render = make_renderer(
        None, spec.network_path, size=spec.size, drift=spec.drift, seed=spec.seed
    )
    encode = make_encoder() if spec.dim is None else make_encoder(dim=spec.dim)
    return render, encode


def encode_tile(task: tuple[_ViewSpec, np.ndarray]) -> np.ndarray:
    """Worker task: float32 [n, Dm] embeddings of the street views at `poses` [n, 3]."""
    spec, poses = task
    render, encode = _views_of(spec)
    return encode_views(encode, render, poses)


def _run_on_workers(
    spec: _ViewSpec, workers: WorkerOptions, progress: bool, poses: list[np.ndarray]
):
    del progress  # the bank's own bar counts the batches
    return map_tasks(
        encode_tile,
        [(spec, p) for p in poses],
        options=workers,
        desc="street views",
        progress=False,
    )
