"""A split made of some of another split's tokens, in the same format (`scenes.split`).

Filters (e.g. `eval.filters`) decide which tokens stay; this module writes them: every
per-token array is cut to the kept tokens in their order, `prev_index` and `group` are
renumbered (a predecessor that was not kept becomes -1), route arrays are re-packed, the
network is copied and a manifest with fresh counts and checksums is written last. The new
split opens with `scenes.open_split` like a generated one.
"""

from __future__ import annotations

import os
import pathlib
import shutil
from collections.abc import Sequence

import numpy as np

from folders import MANIFEST, write_manifest
from scenes.split import NETWORK_FILE, RAGGED_ARRAYS, TOKEN_ARRAYS, Split, command_counts


def write_subset(
    split: Split,
    indices: Sequence[int],
    out_dir: str | os.PathLike,
    *,
    note: dict | None = None,
) -> pathlib.Path:
    """Write the tokens `indices` (ascending, no repeats) of `split` to `out_dir`.

    note: JSON-ready entries added to the new manifest (e.g. {"filter": {...}}); the
    manifest also records `subset_of` (the source's split, config digest and token count)
    and `source_index` ([T'] source index of each written token). ValueError for
    indices that are out of range or not ascending, or for an empty selection; a
    two-stage entry must be written whole (its original, predecessor and stage-2 tokens
    with theirs), else ValueError names the token. In one-stage splits a predecessor that
    is not kept becomes -1 (EC is then dropped for that token). Returns out_dir.
    """
    keep = np.asarray(indices, dtype=np.int64)
    if keep.ndim != 1 or len(keep) == 0:
        raise ValueError("a subset needs at least one token index")
    if keep.min() < 0 or keep.max() >= len(split) or np.any(np.diff(keep) <= 0):
        raise ValueError(f"subset indices must be ascending and within 0..{len(split) - 1}")
    a = split.arrays
    new_index = np.full(len(split), -1, dtype=np.int64)
    new_index[keep] = np.arange(len(keep))
    if split.manifest.get("two_stage"):
        # Every kept token's stage-1 token and predecessor must be kept too.
        for name in ("group", "prev_index"):
            linked = np.asarray(a[name], dtype=np.int64)[keep]
            lost = (linked >= 0) & (new_index[np.maximum(linked, 0)] < 0)
            if lost.any():
                raise ValueError(
                    f"two-stage entry of token {int(keep[lost][0])} is cut ({name} "
                    f"{int(linked[lost][0])} not kept): keep or drop an entry's tokens together"
                )
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if (out / MANIFEST).exists():
        (out / MANIFEST).unlink()
    for name, dtype in TOKEN_ARRAYS.items():
        values = np.asarray(a[name])[keep].astype(dtype)
        if name == "prev_index":
            values = np.where(values >= 0, new_index[np.maximum(values, 0)], -1)
        elif name == "group":
            values = np.where(values >= 0, new_index[np.maximum(values, 0)], -1)
        np.save(out / f"{name}.npy", values, allow_pickle=False)
    for name, offsets_name in RAGGED_ARRAYS.items():
        offsets = np.asarray(a[offsets_name], dtype=np.int64)
        pieces = [np.asarray(a[name][offsets[i] : offsets[i + 1]]) for i in keep]
        counts = np.array([len(p) for p in pieces], dtype=np.int64)
        np.save(
            out / f"{offsets_name}.npy",
            np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            allow_pickle=False,
        )
        np.save(out / f"{name}.npy", np.concatenate(pieces).astype(np.int64), allow_pickle=False)
    shutil.copyfile(split.directory / NETWORK_FILE, out / NETWORK_FILE)
    stage = np.load(out / "stage.npy", allow_pickle=False)
    is_prev = np.load(out / "is_prev.npy", allow_pickle=False)
    command = np.load(out / "command.npy", allow_pickle=False)
    source = split.manifest
    scored = int(np.sum(~is_prev & (stage == 1)))
    manifest = {
        **source,
        "counts": {
            **source["counts"],
            "tokens": int(len(keep)),
            "scored": scored,
            "stage1": int(np.sum(stage == 1)),
            "stage2": int(np.sum(stage == 2)),
            "groups": scored if source.get("two_stage") else 0,
            "commands": command_counts(command),
        },
        # A subset is not what generate_split makes from this config: never reused as such.
        "config_digest": f"subset-of-{source.get('config_digest')}",
        "subset_of": {
            "split": source.get("split"),
            "config_digest": source.get("config_digest"),
            "tokens": int(len(split)),
        },
        "source_index": keep.tolist(),
        **(note or {}),
    }
    write_manifest(out, manifest, source["files"])
    return out


__all__ = ["write_subset"]
