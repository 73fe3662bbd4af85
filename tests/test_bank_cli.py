"""The ``python -m memory_bank`` CLI and the plug-in protocol, on a netgenerate network."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from memory_bank import LaneGraph, MemoryBank, Retriever, netgenerate
from memory_bank.cli import main
from memory_bank.plugins import load_factory, make_encoder, make_renderer


@pytest.fixture(scope="module")
def network(tmp_path_factory):
    return netgenerate(tmp_path_factory.mktemp("cli_net"), "grid", grid_number=3,
                       grid_length=60.0)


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
    result = subprocess.run([sys.executable, "-m", "memory_bank", "build", "--help"],
                            capture_output=True, text=True, check=True)
    for flag in ("--network", "--spacing", "--dtype", "--renderer", "--encoder",
                 "--missing-rate", "--duplicate-rate", "--position-noise", "--overwrite"):
        assert flag in result.stdout
    assert "module:function" in result.stdout


def test_build_info_query(tmp_path, network, capsys):
    out = tmp_path / "bank"
    status = main(["build", "--network", str(network), "--out", str(out), "--quiet",
                   "--renderer", "tests.test_bank_cli:make_test_renderer",
                   "--encoder", "tests.test_bank_cli:make_test_encoder", "--dtype", "float16"])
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
    assert main(["query", str(out), "--x", str(x), "--y", str(y), "--yaw",
                 str(np.degrees(yaw)), "--command", "right", "--json"]) == 0
    answer = json.loads(capsys.readouterr().out)
    priors = Retriever(graph, bank).retrieve(x, y, yaw, 2)
    assert answer["filled"] == int(priors.mask.sum()) > 0
    assert [row["node"] for row in answer["priors"]] == priors.node_ids[priors.mask].tolist()
    np.testing.assert_allclose([row["x_ego"] for row in answer["priors"]],
                               priors.positions[priors.mask, 0], atol=1e-3)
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
    np.testing.assert_array_equal(make_encoder("random-projection", dim=24, seed=3)(images),
                                  values)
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
