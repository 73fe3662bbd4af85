"""The ``python -m memory_bank`` CLI and the plug-in protocol, on a netgenerate network."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from memory_bank import MemoryBank, Retriever
from memory_bank.cli import main
from memory_bank.plugins import load_factory, make_encoder, make_renderer
from roads import LaneGraph, netgenerate


@pytest.fixture(scope="module")
def network(tmp_path_factory):
    return netgenerate(tmp_path_factory.mktemp("cli_net"), "grid", grid_number=3, grid_length=60.0)


def make_test_renderer(graph, network_path):
    """Plug-in factory used through 'tests.test_bank_cli:make_test_renderer'."""
    assert graph.num_lanes > 0 and str(network_path).endswith(".net.xml")

    def render(poses):
        image = np.zeros((len(poses), 4, 4, 3), np.uint8)
        image[..., 0] = np.mod(np.rint(poses[:, 0]), 256).astype(np.uint8)[:, None, None]
        image[..., 1] = np.mod(np.rint(poses[:, 1]), 256).astype(np.uint8)[:, None, None]
        return image

    return render


def make_test_encoder():
    return lambda images: images[:, 0, 0, :2].astype(np.float32)


def test_help_explains_flags():
    result = subprocess.run(
        [sys.executable, "-m", "memory_bank", "build", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    for flag in (
        "--network",
        "--spacing",
        "--dtype",
        "--renderer",
        "--encoder",
        "--missing-rate",
        "--duplicate-rate",
        "--position-noise",
        "--overwrite",
    ):
        assert flag in result.stdout
    assert "module:function" in result.stdout


def test_build_info_query(tmp_path, network, capsys):
    out = tmp_path / "bank"
    status = main(
        [
            "build",
            "--network",
            str(network),
            "--out",
            str(out),
            "--quiet",
            "--renderer",
            "tests.test_bank_cli:make_test_renderer",
            "--encoder",
            "tests.test_bank_cli:make_test_encoder",
            "--dtype",
            "float16",
        ]
    )
    assert status == 0
    bank = MemoryBank.load(out)
    graph = LaneGraph.from_sumo(network)
    # The plug-ins ran: embedding = (x mod 256, y mod 256) of the node's true place.
    expected = np.mod(np.rint(np.asarray(bank.node_xy)), 256)
    np.testing.assert_array_equal(bank.embedding(np.arange(bank.num_nodes)), expected)
    assert bank.manifest["network"] == str(network) and bank.dtype == "float16"
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert ["nodes", str(bank.num_nodes)] in [line.split() for line in text.splitlines()]
    assert ["dtype", "float16"] in [line.split() for line in text.splitlines()]
    # Query at a lane vertex equals the library call.
    lane = int(np.flatnonzero(~graph.is_connector)[0])
    x, y = graph.centerline(lane)[2]
    yaw = graph.vertex_heading[graph.vertex_offsets[lane] + 2]
    assert (
        main(
            [
                "query",
                str(out),
                "--x",
                str(x),
                "--y",
                str(y),
                "--yaw",
                str(np.degrees(yaw)),
                "--command",
                "right",
                "--json",
            ]
        )
        == 0
    )
    answer = json.loads(capsys.readouterr().out)
    priors = Retriever(graph, bank).retrieve(x, y, yaw, 2)
    assert answer["filled"] == int(priors.mask.sum()) > 0
    assert [row["node"] for row in answer["priors"]] == priors.node_ids[priors.mask].tolist()
    np.testing.assert_allclose(
        [row["x_ego"] for row in answer["priors"]], priors.positions[priors.mask, 0], atol=1e-3
    )
    # Errors: one line, exit status 2, nothing overwritten.
    assert main(["build", "--network", str(network), "--out", str(out), "--quiet"]) == 2
    assert "exists" in capsys.readouterr().err
    assert MemoryBank.load(out).dtype == "float16"


def test_builtin_plugins_are_deterministic(network):
    graph = LaneGraph.from_sumo(network)
    render = make_renderer("pattern", graph, network)
    encode = make_encoder("random-projection", dim=24, seed=3)
    poses = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    images = render(poses)
    assert images.dtype == np.uint8 and images.shape == (3, 16, 16, 3)
    assert not np.array_equal(images[0], images[1]) and not np.array_equal(images[0], images[2])
    np.testing.assert_array_equal(render(poses), images)
    values = encode(images)
    assert values.shape == (3, 24) and values.dtype == np.float32
    np.testing.assert_array_equal(make_encoder("random-projection", dim=24, seed=3)(images), values)
    assert not np.array_equal(make_encoder("random-projection", dim=24, seed=4)(images), values)
    # Linear in the centred image: the all-grey image (127.5 is not a uint8) maps near zero.
    grey = np.full((1, 16, 16, 3), 128, np.uint8)
    assert np.abs(encode(grey)).max() < 0.05


def test_plugin_errors():
    with pytest.raises(ValueError, match="package.module:function"):
        load_factory("scenes.street_view")
    with pytest.raises(ValueError, match="cannot import"):
        load_factory("no_such_module_here:make")
    with pytest.raises(ValueError, match="no callable 'nothing'"):
        load_factory("memory_bank.plugins:nothing")
    with pytest.raises(ValueError, match="unknown encoder"):
        make_encoder("siglip")


def test_readme_python_example_runs(tmp_path):
    """The README's memory-bank Python example, on a Berlin bank built here."""
    import pathlib

    readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## Memory bank and retrieval", 1)[1].split("\n## ", 1)[0]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    folder = tmp_path / "berlin"
    assert main(["build", "--out", str(folder), "--quiet", "--dim", "8"]) == 0
    scope: dict = {}
    exec(code.replace("data/banks/berlin", str(folder)), scope)  # noqa: S102 - our README
    assert scope["priors"].mask.sum() == 20
    assert scope["batch"].embeddings.shape == (8, 20, 8)
    assert scope["noisy"].mask.shape == (8, 20)


# ------------------------------------------------------------- no silent wrong result

TEST_PLUGINS = [
    "--renderer",
    "tests.test_bank_cli:make_test_renderer",
    "--encoder",
    "tests.test_bank_cli:make_test_encoder",
    "--quiet",
]


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_overwrite_replaces_only_a_bank(tmp_path, network, capsys):
    build = ["build", "--network", str(network), *TEST_PLUGINS, "--overwrite", "--out"]
    user = tmp_path / "photos"
    user.mkdir()
    (user / "holiday.jpg").write_bytes(b"not ours")
    plain = tmp_path / "notes.txt"
    plain.write_text("mine")
    link = tmp_path / "link"
    link.symlink_to(user)
    before = _listing(tmp_path)
    for out in (user, plain, link):
        assert main([*build, str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "not a memory bank" in err and "Traceback" not in err
    assert _listing(tmp_path) == before  # no .old-*, .partial or lock left behind
    assert (user / "holiday.jpg").read_bytes() == b"not ours" and plain.read_text() == "mine"
    # A bank is replaced.
    bank = tmp_path / "bank"
    assert main([*build, str(bank)]) == 0
    assert main([*build, str(bank), "--dtype", "float16"]) == 0
    assert MemoryBank.load(bank).dtype == "float16"
    assert _listing(tmp_path) == sorted([*before, "bank"])


def test_tampered_bank_is_detected_and_a_second_writer_refused(tmp_path, network, capsys):
    from tests.test_scenes_dataset import _hold_lock

    out = tmp_path / "bank"
    assert main(["build", "--network", str(network), "--out", str(out), *TEST_PLUGINS]) == 0
    MemoryBank.load(out)  # verified once (the build remembered the checksums)
    embeddings = np.load(out / "embeddings.npy", mmap_mode="r+")
    embeddings[:] = 0.0  # overwritten in place: same size
    embeddings.flush()
    del embeddings
    with pytest.raises(ValueError, match="embeddings.npy does not match its sha256"):
        MemoryBank.load(out)
    assert MemoryBank.load(out, verify="size").num_nodes > 0  # --no-verify: sizes only
    # Every file a manifest names is a plain file inside the bank.
    import shutil

    for name, how in (("../node_xy", "not a file inside"), ("node_xy", "is a symlink")):
        copy = tmp_path / f"copy_{how.split()[-1]}"
        shutil.copytree(out, copy)
        manifest = json.loads((copy / "manifest.json").read_text())
        manifest["files"][name] = manifest["files"].pop("node_xy")
        (copy / "manifest.json").write_text(json.dumps(manifest))
        if name == "node_xy":
            (copy / "node_xy.npy").unlink()
            (copy / "node_xy.npy").symlink_to(out / "node_xy.npy")
        with pytest.raises(ValueError, match=how):
            MemoryBank.load(copy, verify="none")
    holder = _hold_lock(out)
    try:
        assert (
            main(
                [
                    "build",
                    "--network",
                    str(network),
                    "--out",
                    str(out),
                    "--overwrite",
                    *TEST_PLUGINS,
                ]
            )
            == 2
        )
        assert f"being written by process {holder.pid}" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()


def test_bank_flags_are_checked(tmp_path, network, capsys):
    from scenes.__main__ import main as scenes_main

    build = ["build", "--network", str(network), "--out", str(tmp_path / "b")]
    for flag, value in (
        ("--spacing", "inf"),
        ("--spacing", "0"),
        ("--position-noise", "inf"),
        ("--missing-rate", "nan"),
        ("--dim", "0"),
        ("--batch-size", "0"),
    ):
        with pytest.raises(SystemExit) as stopped:
            main([*build, flag, value])
        assert stopped.value.code == 2
        assert f"argument {flag}: must be" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["query", str(tmp_path), "--x", "nan", "--y", "0"])
    assert "argument --x: must be a finite number" in capsys.readouterr().err
    for flag, value in (("--drift", "nan"), ("--spacing", "inf")):
        with pytest.raises(SystemExit):
            scenes_main(
                ["build-bank", "--network", str(network), "--out", str(tmp_path / "c"), flag, value]
            )
        assert f"argument {flag}: must be" in capsys.readouterr().err
    from memory_bank import Imperfections

    graph = LaneGraph.from_sumo(network)
    for value in (float("inf"), float("nan")):
        with pytest.raises(ValueError, match="spacing must be a finite number > 0"):
            MemoryBank.build(
                graph, make_test_encoder(), make_test_renderer(graph, network), spacing=value
            )
        with pytest.raises(ValueError, match="position_noise must be a finite number >= 0"):
            Imperfections(position_noise=value)
    assert _listing(tmp_path) == []
