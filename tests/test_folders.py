"""folders: one verify vocabulary for every folder format (banks and splits alike)."""

from __future__ import annotations

import pytest

from folders import VERIFY_LEVELS, check_verify
from memory_bank import MemoryBank
from scenes.split import open_split


def test_one_verify_vocabulary_for_banks_and_splits(tmp_path):
    assert VERIFY_LEVELS == ("full", "size", "none")
    assert [check_verify(level) for level in VERIFY_LEVELS] == list(VERIFY_LEVELS)
    message = "verify must be 'full', 'size' or 'none', got 'fast'"
    for opener in (MemoryBank.load, open_split):
        with pytest.raises(ValueError, match=message):
            opener(tmp_path, verify="fast")


def test_array_folder_round_trip_both_layouts_and_errors(tmp_path):
    import json

    import numpy as np

    from folders import (
        MANIFEST,
        NoManifestError,
        read_array_folder,
        sha256_file,
        write_array_folder,
        write_manifest,
    )

    values = {"xy": np.arange(6.0).reshape(3, 2), "names": np.asarray(["a", "bc"])}
    # Bare keys are stored as <key>.npy (banks); keys with a suffix name the file (splits).
    for keys in (("xy", "names"), ("xy.npy", "names.npy")):
        folder = tmp_path / keys[0]
        arrays = dict(zip(keys, values.values(), strict=True))
        written = write_array_folder(folder, arrays, {"format": "demo", "format_version": 2})
        assert sorted(p.name for p in folder.iterdir()) == [MANIFEST, "names.npy", "xy.npy"]
        assert json.loads((folder / MANIFEST).read_text()) == written
        assert written["files"][keys[0]] == {
            "shape": [3, 2],
            "dtype": "float64",
            "bytes": (folder / "xy.npy").stat().st_size,
            "sha256": sha256_file(folder / "xy.npy"),
        }
        manifest, read = read_array_folder(folder, kind="demo", version=2, required=("xy",))
        assert manifest == written and sorted(read) == ["names", "xy"]
        np.testing.assert_array_equal(read["xy"], values["xy"])
        np.testing.assert_array_equal(read["names"], values["names"])
    # The same manifest for files written in place, a non-array file listed too.
    in_place = tmp_path / "in_place"
    in_place.mkdir()
    for name, array in values.items():
        np.save(in_place / f"{name}.npy", array, allow_pickle=False)
    (in_place / "net.xml").write_text("<net/>")
    written = write_manifest(
        in_place, {"format": "demo", "format_version": 2}, ["xy.npy", "names.npy", "net.xml"]
    )
    assert written["files"]["net.xml"] == {"bytes": 6, "sha256": sha256_file(in_place / "net.xml")}
    assert {k: v for k, v in written["files"].items() if k != "net.xml"} == json.loads(
        (tmp_path / "xy.npy" / MANIFEST).read_text()
    )["files"]
    assert sorted(read_array_folder(in_place, kind="demo")[1]) == ["names", "xy"]
    # Errors name the folder or the file, in one line each.
    with pytest.raises(FileNotFoundError, match="no vocabulary at"):
        read_array_folder(tmp_path / "nothing", kind="demo", what="vocabulary")
    with pytest.raises(ValueError, match="has no manifest.json"):
        read_array_folder(tmp_path / "nothing", kind="demo")
    assert issubclass(NoManifestError, ValueError)
    with pytest.raises(ValueError, match=r"is not a demo manifest \(format 'demo'\)") as error:
        read_array_folder(in_place, kind="other", what="demo")
    assert "\n" not in str(error.value)
    with pytest.raises(
        ValueError, match="unknown format version 2; this code reads demo version 3"
    ):
        read_array_folder(in_place, kind="demo", version=3)
    with pytest.raises(ValueError, match=r"lists no file for \['poses'\]"):
        read_array_folder(in_place, kind="demo", required=("poses",))
    np.save(in_place / "xy.npy", values["xy"].astype(np.float32), allow_pickle=False)
    with pytest.raises(ValueError, match="xy.npy has .* bytes"):
        read_array_folder(in_place, kind="demo", verify="size")
    np.save(in_place / "xy.npy", values["xy"][::-1].copy(), allow_pickle=False)
    with pytest.raises(ValueError, match="xy.npy does not match its sha256"):
        read_array_folder(in_place, kind="demo")
    read_array_folder(in_place, kind="demo", verify="size")  # same size: only sha256 tells
    np.save(in_place / "xy.npy", values["xy"].reshape(2, 3), allow_pickle=False)
    with pytest.raises(ValueError, match=r"xy.npy holds float64 \(2, 3\), the manifest says"):
        read_array_folder(in_place, kind="demo", verify="size")
    with pytest.raises(ValueError, match="verify must be"):
        read_array_folder(in_place, kind="demo", verify=True)
