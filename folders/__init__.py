"""Folders we write and read back: one format, one writer at a time, checksums verified once.

The ground floor under every folder format of the project (memory banks, splits, metric
caches, vocabularies, training runs, reports): the manifest's name, how thoroughly a folder
is checked on open (`VERIFY_LEVELS`, one vocabulary for all of them), the write lock, the
sha256 cache, and the one writer and reader of a manifest folder: `write_array_folder`
(arrays + `manifest.json` with every file's bytes, sha256, shape and dtype, replaced
atomically), `write_manifest` (the same manifest for files written in place) and
`read_array_folder` / `read_manifest` / `checked_files` (format, version and files checked,
one-line errors).

`writer_lock(folder)` lets one process write a folder (a bank, a split, a report, a
training run); a second writer gets one clear error instead of interleaving its files with
the first one's. `verify_sha256(path, expected)` checks a file against the sha256 of its
manifest and remembers the verdict keyed by the file's (size, mtime_ns, ctime_ns, inode),
so the second open of an unchanged bank or split costs a few `stat` calls; any write to
the file changes the key and it is hashed again.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import hashlib
import json
import os
import pathlib
import shutil
import socket
import time
import uuid
from collections.abc import Iterable, Iterator, Mapping

import numpy as np

# A lock file that holds no owner yet (its writer was killed between create and write) is
# taken as stale after this many seconds.
_EMPTY_LOCK_STALE_S = 30.0
_HELD: set[str] = set()
# The file that describes a bank, a split or any other folder in our formats.
MANIFEST = "manifest.json"
# How a folder is checked when it is opened: "full" every file's sha256 (the verdict cached,
# see `verify_sha256`), "size" sizes (and, for arrays, headers) only, "none" nothing.
VERIFY_LEVELS = ("full", "size", "none")


class FolderBusyError(ValueError):
    """Another process is writing the folder (raised instead of corrupting it)."""


def lock_path(folder: str | os.PathLike[str]) -> pathlib.Path:
    """The lock file of `folder`: `.<name>.lock` beside it (a folder replaced by a rename
    keeps its lock)."""
    folder = pathlib.Path(folder).absolute()
    return folder.with_name(f".{folder.name}.lock")


def _owner_alive(owner: dict) -> bool:
    if owner.get("host") != socket.gethostname():
        return True  # another machine's process: we cannot tell, so it holds the lock
    try:
        os.kill(int(owner["pid"]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def writer_lock(folder: str | os.PathLike[str]) -> Iterator[pathlib.Path]:
    """Hold the write lock of `folder` for the `with` block (re-entrant in one process).

    The lock is a file created with O_EXCL holding the owner's pid and host; a lock whose
    process is gone (same host) is stale and taken over. FolderBusyError naming the folder,
    the owner and the lock file when a live process holds it.
    """
    lock = lock_path(folder)
    key = str(lock)
    if key in _HELD:
        yield lock
        return
    lock.parent.mkdir(parents=True, exist_ok=True)
    for _attempt in range(3):
        try:
            handle = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                owner = json.loads(lock.read_text() or "{}")
                age = time.time() - lock.stat().st_mtime
            except (OSError, ValueError):
                owner, age = {}, 0.0
            stale = not _owner_alive(owner) if "pid" in owner else age > _EMPTY_LOCK_STALE_S
            if stale:
                with contextlib.suppress(FileNotFoundError):
                    lock.unlink()
                continue
            who = "a process"
            if "pid" in owner:
                who = f"process {owner['pid']} on {owner.get('host')}"
            raise FolderBusyError(
                f"{pathlib.Path(folder)} is being written by {who} (lock {lock}); wait for it "
                f"to finish, or delete {lock} if that process is gone"
            ) from None
        with os.fdopen(handle, "w") as file:
            json.dump({"pid": os.getpid(), "host": socket.gethostname()}, file)
        break
    else:  # pragma: no cover - three stale locks in a row: another writer races us
        raise FolderBusyError(f"{pathlib.Path(folder)}: could not take the lock {lock}")
    _HELD.add(key)
    try:
        yield lock
    finally:
        _HELD.discard(key)
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()


# --------------------------------------------------------------------- verified checksums


def check_verify(verify: str) -> str:
    """`verify` when it is one of `VERIFY_LEVELS`; otherwise ValueError naming them."""
    if verify not in VERIFY_LEVELS:
        raise ValueError(f"verify must be 'full', 'size' or 'none', got {verify!r}")
    return verify


def manifest_sha256(folder: str | os.PathLike[str] | None) -> str | None:
    """sha256 of `folder`'s manifest (it names the format version and every file's sha256,
    so it identifies the folder's content); None for no folder or one without a manifest."""
    if folder is None:
        return None
    path = pathlib.Path(folder) / MANIFEST
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file, read in 4 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def cache_dir() -> pathlib.Path:
    """Where verdicts are remembered: `$PRIOREYE_CACHE`, else `$XDG_CACHE_HOME/prioreye`,
    else `~/.cache/prioreye` (outside the data folders, so their bytes stay untouched)."""
    if os.environ.get("PRIOREYE_CACHE"):
        return pathlib.Path(os.environ["PRIOREYE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "prioreye"


def _stat_key(path: pathlib.Path) -> list[int]:
    stat = path.stat()
    return [stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns, stat.st_ino, stat.st_dev]


def _cache_file(folder: pathlib.Path) -> pathlib.Path:
    return cache_dir() / "verified" / f"{_folder_key(os.path.abspath(folder))}.json"


@functools.lru_cache(maxsize=1024)
def _folder_key(folder: str) -> str:
    return hashlib.sha256(os.path.realpath(folder).encode()).hexdigest()[:24]


# Parsed cache files of this process, keyed by path, with the cache file's (mtime, size).
_PARSED: dict[pathlib.Path, tuple[tuple[int, int], dict]] = {}


def _read_cache(folder: pathlib.Path) -> dict:
    file = _cache_file(folder)
    try:
        stat = file.stat()
        seen = _PARSED.get(file)
        if seen is not None and seen[0] == (stat.st_mtime_ns, stat.st_size):
            return dict(seen[1])
        entries = json.loads(file.read_text())
    except (OSError, ValueError):
        return {}
    _PARSED[file] = ((stat.st_mtime_ns, stat.st_size), entries)
    return dict(entries)


def _write_cache(folder: pathlib.Path, entries: dict) -> None:
    """Best effort: a read-only cache only costs a re-hash next time."""
    file = _cache_file(folder)
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        temporary = file.with_name(f"{file.name}.{os.getpid()}.tmp")
        temporary.write_text(json.dumps(entries, sort_keys=True))
        os.replace(temporary, file)
    except OSError:
        pass


def remember_sha256(path: str | os.PathLike[str], sha256: str) -> None:
    """Record that `path` (as it is now) has `sha256`, e.g. right after writing it."""
    path = pathlib.Path(path)
    entries = _read_cache(path.parent)
    entries[path.name] = {"stat": _stat_key(path), "sha256": sha256}
    _write_cache(path.parent, entries)


def verify_sha256(path: str | os.PathLike[str], expected: str) -> bool:
    """Whether the file at `path` has sha256 `expected`; hashes it only when it changed
    (size, mtime, ctime, inode) since a verdict was last remembered."""
    path = pathlib.Path(path)
    entries = _read_cache(path.parent)
    key = _stat_key(path)
    known = entries.get(path.name)
    if known and known.get("stat") == key and known.get("sha256") == expected:
        return True
    actual = sha256_file(path)
    if _stat_key(path) == key:  # not written while it was read
        entries[path.name] = {"stat": key, "sha256": actual}
        _write_cache(path.parent, entries)
    return actual == expected


def plain_file_inside(folder: pathlib.Path, name: str) -> pathlib.Path:
    """`folder / name` for a manifest's file name; ValueError unless it names a plain file
    inside `folder` (no absolute path, no `..`, no symlink)."""
    relative = pathlib.PurePath(name)
    if relative.is_absolute() or ".." in relative.parts or not relative.parts:
        raise ValueError(f"{folder}: manifest names {name!r}, which is not a file inside it")
    path = folder / relative
    if path.is_symlink():
        raise ValueError(f"{path} is a symlink; a manifest's files must be plain files")
    return path


# --------------------------------------------------------------------- manifest folders
#
# A folder in our format: `manifest.json` (the format's name and version, the caller's
# entries, and `files`: for each file its bytes and sha256, and for a `.npy` array its
# shape and dtype) beside the files it lists. A key of `files` with a suffix is the file's
# name ("token.npy", "network.net.xml": the split's and the metric cache's layout); a bare
# key is an array stored as `<key>.npy` (the bank's and the vocabularies' layout).


class NoManifestError(FileNotFoundError, ValueError):
    """A folder without a manifest: not one of ours, or its writing did not finish."""


def file_name(key: str) -> str:
    """The file a manifest's `files` key names: the key itself when it has a suffix, else
    `<key>.npy`."""
    return key if pathlib.PurePath(key).suffix else f"{key}.npy"


def checked_files(
    directory: pathlib.Path, manifest: dict, *, verify: str, what: str, remedy: str
) -> dict[str, pathlib.Path]:
    """The path of every file in `manifest["files"]` (key -> path, see `file_name`): a
    plain file inside `directory` with the recorded size (verify "size" or "full") and
    sha256 (verify "full"). ValueError naming the file (`what` says whose, e.g. "split
    file") and ending with `remedy`."""
    paths = {}
    for key, entry in manifest.get("files", {}).items():
        path = plain_file_inside(directory, file_name(key))
        if not path.is_file():
            raise ValueError(f"{what} {path} is missing; {remedy}")
        if verify != "none" and path.stat().st_size != entry["bytes"]:
            raise ValueError(
                f"{what} {path} has {path.stat().st_size} bytes, manifest says "
                f"{entry['bytes']} (truncated or replaced); {remedy}"
            )
        if verify == "full" and not verify_sha256(path, entry["sha256"]):
            raise ValueError(
                f"{what} {path} does not match its sha256 in the manifest (changed after "
                f"it was written); {remedy}"
            )
        paths[key] = path
    return paths


def read_manifest(
    folder: str | os.PathLike[str],
    *,
    kind: str,
    version: int | None = None,
    what: str | None = None,
    remedy: str = "delete the folder to rebuild it",
) -> dict:
    """The manifest of `folder`, checked to say `"format": kind` (and `"format_version":
    version` unless None). NoManifestError (a FileNotFoundError and a ValueError) for a
    folder without one; ValueError for one that is not JSON, of another format or of
    another version. Each error is one line naming the file, `what` the folder is (default
    `kind`, e.g. "memory bank") and ending with `remedy`."""
    folder = pathlib.Path(folder)
    what = what or kind
    path = folder / MANIFEST
    if not path.is_file():
        raise NoManifestError(
            f"no {what} at {folder}: it has no {MANIFEST} (not a {what}, or its writing did "
            f"not finish); {remedy}"
        )
    try:
        manifest = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not valid JSON ({error}); {remedy}") from None
    found = manifest.get("format") if isinstance(manifest, dict) else None
    if found != kind:
        raise ValueError(f"{path} is not a {what} manifest (format {found!r}); {remedy}")
    if version is not None and manifest.get("format_version") != version:
        raise ValueError(
            f"{path}: unknown format version {manifest.get('format_version')!r}; this code "
            f"reads {what} version {version}; {remedy}"
        )
    return manifest


def read_array_folder(
    folder: str | os.PathLike[str],
    *,
    kind: str,
    version: int | None = None,
    verify: str = "full",
    what: str | None = None,
    remedy: str = "delete the folder to rebuild it",
    required: tuple[str, ...] = (),
) -> tuple[dict, dict[str, np.ndarray]]:
    """(manifest, name -> read-only memory-mapped array) of a folder in our format (see
    `read_manifest` for `kind`, `version`, `what` and `remedy`): every file checked as
    `verify` says (`checked_files`), every `.npy` file opened with the shape and dtype its
    manifest records (name: the file's name without `.npy`; other files are only checked),
    and `required` arrays present. ValueError in one line naming the file otherwise."""
    check_verify(verify)
    folder = pathlib.Path(folder)
    what = what or kind
    manifest = read_manifest(folder, kind=kind, version=version, what=what, remedy=remedy)
    files = checked_files(folder, manifest, verify=verify, what=f"{what} file", remedy=remedy)
    arrays = {}
    for key, path in files.items():
        if path.suffix != ".npy":
            continue
        try:
            array = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as error:
            raise ValueError(f"{what} file {path} cannot be read ({error}); {remedy}") from None
        entry = manifest["files"][key]
        if list(array.shape) != list(entry["shape"]) or str(array.dtype) != entry["dtype"]:
            raise ValueError(
                f"{what} file {path} holds {array.dtype} {array.shape}, the manifest says "
                f"{entry['dtype']} {tuple(entry['shape'])}; {remedy}"
            )
        arrays[path.name[: -len(".npy")]] = array
    missing = [name for name in required if name not in arrays]
    if missing:
        raise ValueError(f"{folder / MANIFEST} lists no file for {missing}; {remedy}")
    return manifest, arrays


def file_entries(folder: pathlib.Path, keys: Iterable[str]) -> dict[str, dict]:
    """The manifest's `files` entries of files `keys` (see `file_name`) already written in
    `folder`: bytes and sha256, and the shape and dtype of a `.npy` array."""
    files = {}
    for key in keys:
        path = folder / file_name(key)
        entry: dict = {"bytes": path.stat().st_size, "sha256": sha256_file(path)}
        if path.suffix == ".npy":
            array = np.load(path, mmap_mode="r", allow_pickle=False)
            entry.update(shape=list(array.shape), dtype=str(array.dtype))
            del array
        files[key] = entry
    return files


def write_manifest(folder: str | os.PathLike[str], manifest: dict, keys: Iterable[str]) -> dict:
    """Describe files `keys` of `folder` (`file_entries`), remember their sha256 and write
    `manifest.json` (`manifest`'s entries and `files`) last, atomically (a temporary file
    renamed), so a folder with a manifest is complete. For a folder written in place (a
    split); `write_array_folder` writes a whole folder beside its target. Returns the
    manifest written."""
    folder = pathlib.Path(folder)
    written = {**manifest, "files": file_entries(folder, keys)}
    _dump_manifest(folder, written)
    for key, entry in written["files"].items():
        remember_sha256(folder / file_name(key), entry["sha256"])
    return written


def _dump_manifest(folder: pathlib.Path, manifest: dict) -> None:
    temporary = folder / f"{MANIFEST}.tmp"
    temporary.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    os.replace(temporary, folder / MANIFEST)


def replace_directory(staging: pathlib.Path, target: pathlib.Path) -> None:
    """Move `staging` to `target`; an old `target` is removed only after the move."""
    if target.exists():
        old = target.with_name(f".{target.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(target, old)
        os.replace(staging, target)
        shutil.rmtree(old)
    else:
        os.replace(staging, target)


def write_array_folder(
    target: str | os.PathLike[str], arrays: Mapping[str, np.ndarray], manifest: dict
) -> dict:
    """Write `arrays` (manifest key -> array, stored as `file_name(key)` in the memory order
    it has, as `np.save` writes it; no pickle) and `manifest.json` (`manifest`'s entries
    and `files`, see `file_entries`) into `target`, atomically: the files go to a staging
    folder beside it that replaces `target` when complete, under the folder's
    `writer_lock` (a staging folder a killed writer left is removed). Returns the manifest
    written."""
    target = pathlib.Path(target)
    with writer_lock(target):
        for stale in target.parent.glob(f".{glob.escape(target.name)}.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        staging = target.with_name(f".{target.name}.tmp-{uuid.uuid4().hex[:8]}")
        staging.mkdir(parents=True)
        try:
            for key, array in arrays.items():
                np.save(staging / file_name(key), np.asarray(array), allow_pickle=False)
            written = {**manifest, "files": file_entries(staging, arrays)}
            _dump_manifest(staging, written)
            replace_directory(staging, target)
        finally:
            if staging.exists():
                shutil.rmtree(staging)
        for key, entry in written["files"].items():  # the first read need not hash them again
            remember_sha256(target / file_name(key), entry["sha256"])
    return written
