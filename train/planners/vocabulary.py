"""The scoring planner's fixed trajectory vocabulary: k-means of human futures.

GTRS-Dense scores every entry of a fixed set of trajectories built by clustering the
training split's logged futures (its vocabularies hold 4,096 to 16,384 entries). Ours are
the k-means centres of the split's futures, 8 poses (x, y metres, heading rad) in the ego
frame at t = 0, clustered on the 16 x, y coordinates: metres are the unit of the imitation
distance, and a heading in radians on the same axes would weigh ~1 m as much as a full
turn. An entry's heading at each pose is the circular mean of its members' headings.

k-means++ seeding from `numpy.random.default_rng(seed)`, then a fixed number of Lloyd
iterations (stopping early when no assignment changes; an emptied cluster takes the point
farthest from its centre), so the vocabulary is a pure function of (futures, size, seed,
iterations). It is stored with the run as `manifest.json` + `poses.npy` (no pickle).
"""

from __future__ import annotations

import hashlib
import os
import pathlib
from typing import Any

import numpy as np

from folders import read_array_folder, write_array_folder

FORMAT = "prioreye-trajectory-vocabulary"
FORMAT_VERSION = 1
FOLDER = "vocabulary"


def initial_centers(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: the first centre uniformly, each next one drawn with probability
    proportional to the squared distance to the nearest centre so far (ties to an already
    chosen point have probability 0). points float64 [n, d] -> indices int64 [count]."""
    n = len(points)
    chosen = [int(rng.integers(n))]
    nearest = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for _ in range(1, count):
        total = float(nearest.sum())
        if total <= 0.0:  # fewer distinct points than centres (checked by the caller)
            raise ValueError("k-means++ ran out of distinct points")
        pick = int(np.searchsorted(np.cumsum(nearest), rng.random() * total, side="right"))
        pick = min(pick, n - 1)
        chosen.append(pick)
        nearest = np.minimum(nearest, np.sum((points - points[pick]) ** 2, axis=1))
    return np.asarray(chosen, dtype=np.int64)


def squared_distances(points: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """float64 [n, k]: squared Euclidean distance of every point to every centre."""
    return np.sum((points[:, None, :] - centers[None, :, :]) ** 2, axis=-1)


def lloyd(
    points: np.ndarray, centers: np.ndarray, iterations: int
) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd iterations from `centers` [k, d]: assign each point to its nearest centre
    (lowest index on a tie), move each centre to its members' mean; a centre left without
    members moves to the point farthest from its own centre. Stops early once no assignment
    changes. Returns (centres float64 [k, d], assignment int64 [n])."""
    centers = np.array(centers, dtype=np.float64)
    assignment = np.full(len(points), -1, dtype=np.int64)
    for _ in range(iterations):
        distance = squared_distances(points, centers)
        new = np.argmin(distance, axis=1)
        if np.array_equal(new, assignment):
            break
        assignment = new
        counts = np.bincount(assignment, minlength=len(centers))
        sums = np.zeros_like(centers)
        np.add.at(sums, assignment, points)
        own = distance[np.arange(len(points)), assignment]
        for cluster in np.flatnonzero(counts == 0):
            # Only a cluster with another member gives a point away (never emptied).
            far = int(np.argmax(np.where(counts[assignment] > 1, own, -1.0)))
            donor = assignment[far]
            sums[donor] -= points[far]
            counts[donor] -= 1
            sums[cluster], counts[cluster] = points[far], 1
            assignment[far] = cluster
            own[far] = -1.0
        centers = sums / counts[:, None]
    return centers, assignment


def kmeans(
    points: np.ndarray, count: int, *, seed: int, iterations: int
) -> tuple[np.ndarray, np.ndarray]:
    """k-means++ then Lloyd: (centres float64 [count, d], assignment int64 [n]) of points
    [n, d]. ValueError when there are fewer distinct points than `count`."""
    points = np.asarray(points, dtype=np.float64)
    distinct = len(np.unique(points, axis=0))
    if distinct < count:
        raise ValueError(
            f"{distinct} distinct human futures cannot make a vocabulary of {count} entries; "
            "lower vocabulary.size or train on a larger split"
        )
    rng = np.random.default_rng(seed)
    start = points[initial_centers(points, count, rng)]
    return lloyd(points, start, iterations)


def build_vocabulary(futures: np.ndarray, *, size: int, seed: int, iterations: int) -> np.ndarray:
    """The vocabulary of human futures [T, P, 3] (x, y m, heading rad, ego frame):
    float32 [size, P, 3], entries in k-means order, headings the circular mean of each
    entry's members."""
    futures = np.asarray(futures, dtype=np.float64)
    if futures.ndim != 3 or futures.shape[-1] != 3:
        raise ValueError(f"human futures must be [T, P, 3], got {futures.shape}")
    finite = np.all(np.isfinite(futures), axis=(1, 2))
    futures = futures[finite]
    count, poses = futures.shape[:2]
    centers, assignment = kmeans(
        futures[..., :2].reshape(count, 2 * poses), size, seed=seed, iterations=iterations
    )
    sines = np.zeros((size, poses))
    cosines = np.zeros((size, poses))
    np.add.at(sines, assignment, np.sin(futures[..., 2]))
    np.add.at(cosines, assignment, np.cos(futures[..., 2]))
    heading = np.arctan2(sines, cosines)
    vocabulary = np.concatenate([centers.reshape(size, poses, 2), heading[..., None]], axis=-1)
    return vocabulary.astype(np.float32)


def vocabulary_digest(vocabulary: np.ndarray) -> str:
    """sha256 of the vocabulary's float32 bytes and shape (the target cache's key)."""
    values = np.ascontiguousarray(vocabulary, dtype=np.float32)
    return hashlib.sha256(str(values.shape).encode() + values.tobytes()).hexdigest()


def save_vocabulary(
    folder: str | os.PathLike, vocabulary: np.ndarray, source: dict[str, Any]
) -> pathlib.Path:
    """Write the vocabulary as `manifest.json` + `poses.npy`; `source` (split digest, size,
    seed, iterations) is recorded in the manifest."""
    folder = pathlib.Path(folder)
    write_array_folder(
        folder,
        {"poses": np.asarray(vocabulary, np.float32)},
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "source": source,
            "sha256_values": vocabulary_digest(vocabulary),
        },
    )
    return folder


def load_vocabulary(folder: str | os.PathLike, *, verify: bool = True) -> tuple[np.ndarray, dict]:
    """(vocabulary float32 [V, P, 3], manifest) of a folder `save_vocabulary` wrote."""
    manifest, arrays = read_array_folder(
        folder,
        kind=FORMAT,
        version=FORMAT_VERSION,
        verify="full" if verify else "size",
        what="trajectory vocabulary",
        required=("poses",),
    )
    return np.asarray(arrays["poses"], np.float32), manifest
