"""``python -m memory_bank build | info | query | import-pickle``: the library as a CLI."""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from collections.abc import Sequence

import numpy as np

from folders import VERIFY_LEVELS
from memory_bank.bank import DEFAULT_SPACING, EMBEDDING_DTYPES, Imperfections, MemoryBank
from memory_bank.importers import import_pickle_bank
from memory_bank.numbers import number_arg
from memory_bank.plugins import make_encoder, make_renderer
from memory_bank.retrieval import NUM_PRIORS, STRATEGIES, Retriever
from roads.lane_graph import LaneGraph
from roads.navsim import COMMAND_NAMES
from roads.networks import BERLIN, resolve_network

# Share of nodes: missing / shared captures.
UNIT_RATE = number_arg(float, low=0, high=1, high_open=True)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m memory_bank",
        description="Build, inspect and query memory banks of street-level embeddings placed "
        "along the lanes of a SUMO road network.",
    )
    commands = parser.add_subparsers(dest="action", required=True)

    build = commands.add_parser(
        "build",
        help="place nodes along every lane, render, encode, save",
        description="Build a bank: nodes every --spacing m along every lane and lane connector, "
        "each rendered by --renderer and embedded by --encoder, saved as a folder "
        "(manifest.json + .npy). Interrupted builds resume when rerun.",
    )
    build.add_argument(
        "--network",
        default=BERLIN,
        help="'berlin' (the OSM Berlin network inside eclipse-sumo, default) or "
        "the path of a SUMO .net.xml(.gz)",
    )
    build.add_argument(
        "--out", required=True, type=pathlib.Path, help="folder to write the bank to"
    )
    build.add_argument(
        "--spacing",
        type=number_arg(float, low=0, low_open=True),
        default=DEFAULT_SPACING,
        help="metres between nodes along a lane (default %(default)s)",
    )
    build.add_argument(
        "--dtype",
        choices=EMBEDDING_DTYPES,
        default="float32",
        help="stored embedding type; int8 keeps a float32 scale per node",
    )
    build.add_argument(
        "--renderer",
        default="pattern",
        help="'pattern' (built-in pose pattern, not a street picture) or a "
        "factory 'package.module:function' called as f(graph, network_path)",
    )
    build.add_argument(
        "--encoder",
        default="random-projection",
        help="'random-projection' (built-in fixed random map, not a learned "
        "encoder) or a factory 'package.module:function' called as f()",
    )
    build.add_argument(
        "--dim",
        type=number_arg(int, low=1),
        default=768,
        help="embedding size of the built-in random-projection encoder",
    )
    build.add_argument(
        "--batch-size",
        type=number_arg(int, low=1),
        default=64,
        help="images rendered and encoded per call (default %(default)s)",
    )
    build.add_argument(
        "--missing-rate",
        type=UNIT_RATE,
        default=0.0,
        help="probability a node has no image and is left out",
    )
    build.add_argument(
        "--duplicate-rate",
        type=UNIT_RATE,
        default=0.0,
        help="probability a node shares the previous node's capture",
    )
    build.add_argument(
        "--position-noise",
        type=number_arg(float, low=0),
        default=0.0,
        help="std (m) of noise on recorded node positions",
    )
    build.add_argument(
        "--seed",
        type=number_arg(int, low=0),
        default=0,
        help="seed of the imperfections and of the built-in encoder",
    )
    build.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing bank at --out (only once the new one is done)",
    )
    build.add_argument("--quiet", action="store_true", help="no progress bar")

    info = commands.add_parser(
        "info",
        help="print a bank's manifest summary",
        description="Open a bank (checking it) and print its summary.",
    )
    info.add_argument("bank", type=pathlib.Path, help="bank folder")
    info.add_argument(
        "--verify",
        choices=VERIFY_LEVELS,
        default="full",
        help="full: sha256 of every file; size: sizes and headers only; none",
    )
    info.add_argument("--json", action="store_true", help="print the whole manifest as JSON")

    query = commands.add_parser(
        "query",
        help="retrieve the priors for one pose and command",
        description="Retrieve N priors for a map-frame pose and a driving command and print "
        "one row per slot: node, lane, ego-frame position.",
    )
    query.add_argument("bank", type=pathlib.Path, help="bank folder")
    query.add_argument(
        "--network",
        default=None,
        help="network the bank was built on (default: the one it records)",
    )
    query.add_argument("--x", type=number_arg(float), required=True, help="map-frame x (m)")
    query.add_argument("--y", type=number_arg(float), required=True, help="map-frame y (m)")
    query.add_argument(
        "--yaw",
        type=number_arg(float),
        default=0.0,
        help="heading in degrees, counter-clockwise from +x (default 0)",
    )
    query.add_argument(
        "--command",
        choices=COMMAND_NAMES,
        default="forward",
        help="driving command (NAVSIM order left, forward, right, unknown)",
    )
    query.add_argument(
        "--strategy",
        choices=STRATEGIES,
        default="intention",
        help="intention-guided (paper) or proximity (N nearest nodes)",
    )
    query.add_argument(
        "--num-priors",
        type=number_arg(int, low=1),
        default=NUM_PRIORS,
        help="N slots of 5 m (default %(default)s)",
    )
    query.add_argument("--json", action="store_true", help="print the result as JSON")

    importer = commands.add_parser(
        "import-pickle",
        help="convert the authors' release pickle bank",
        description="Convert a release bank (pickle: map -> lane -> node -> {x, y, embedding, "
        "...}) to our folder format. Unpickling runs code: --trusted is required.",
    )
    importer.add_argument("pickle", type=pathlib.Path, help="the .pkl file")
    importer.add_argument(
        "--network",
        required=True,
        help="'berlin' or a SUMO .net.xml whose lane ids the pickle uses",
    )
    importer.add_argument("--out", required=True, type=pathlib.Path, help="bank folder")
    importer.add_argument("--map", default=None, help="map name inside the pickle")
    importer.add_argument(
        "--dtype", choices=EMBEDDING_DTYPES, default="float32", help="stored embedding type"
    )
    importer.add_argument(
        "--skip-unknown-lanes",
        action="store_true",
        help="drop lanes the network lacks instead of failing",
    )
    importer.add_argument(
        "--trusted", action="store_true", help="confirm the pickle comes from a source you trust"
    )
    importer.add_argument("--overwrite", action="store_true", help="replace --out")
    return parser


def _build(args: argparse.Namespace) -> int:
    path = resolve_network(args.network)[0]
    graph = LaneGraph.from_sumo(path)
    encoder = make_encoder(args.encoder, dim=args.dim, seed=args.seed)
    if args.encoder == "random-projection":
        encoder_name = f"random-projection(dim={args.dim}, seed={args.seed})"
    else:
        # A plug-in may name itself (version, weights) through an attribute ``name``.
        encoder_name = str(getattr(encoder, "name", args.encoder))
    bank = MemoryBank.build(
        graph,
        encoder,
        make_renderer(args.renderer, graph, path),
        spacing=args.spacing,
        batch_size=args.batch_size,
        dtype=args.dtype,
        imperfections=Imperfections(
            missing_rate=args.missing_rate,
            duplicate_rate=args.duplicate_rate,
            position_noise=args.position_noise,
            seed=args.seed,
        ),
        encoder_name=encoder_name,
        renderer_name=args.renderer,
        network=args.network,
        map_name=BERLIN if args.network == BERLIN else path.name.split(".")[0],
        directory=args.out,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(
        f"built {bank.num_nodes} nodes x {bank.dim} ({bank.dtype}) on {graph.num_lanes} "
        f"lanes of {path.name} -> {args.out}"
    )
    return 0


def _info(args: argparse.Namespace) -> int:
    bank = MemoryBank.load(args.bank, verify=args.verify)
    manifest = bank.manifest
    if args.json:
        print(json.dumps(manifest, indent=2, sort_keys=True))
        return 0
    size = sum(entry["bytes"] for entry in manifest["files"].values())
    lanes = np.diff(np.asarray(bank.lane_node_offsets))
    rows = [
        ("map", manifest["map_name"]),
        ("network", manifest.get("network")),
        ("format version", manifest["format_version"]),
        ("nodes", bank.num_nodes),
        ("lanes with nodes", f"{int((lanes > 0).sum())} of {len(lanes)}"),
        ("spacing (m)", manifest["spacing"]),
        ("encoder", manifest["encoder"]["name"]),
        ("dim", bank.dim),
        ("dtype", bank.dtype),
        ("renderer", manifest["renderer"]),
        ("imperfections", json.dumps(manifest["imperfections"], sort_keys=True)),
        ("size on disk (MB)", f"{size / 1e6:.2f}"),
        ("checked", args.verify),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    return 0


def _query(args: argparse.Namespace) -> int:
    bank = MemoryBank.load(args.bank, verify="size")
    network = args.network or bank.manifest.get("network")
    if not network:
        raise ValueError(f"{args.bank} does not record its network; pass --network")
    graph = LaneGraph.from_sumo(resolve_network(network)[0])
    retriever = Retriever(graph, bank, num_priors=args.num_priors, strategy=args.strategy)
    command = COMMAND_NAMES.index(args.command)
    priors = retriever.retrieve(args.x, args.y, math.radians(args.yaw), command)
    rows = []
    for slot in range(retriever.num_priors):
        if priors.mask[slot]:
            rows.append(
                {
                    "slot": slot,
                    "node": int(priors.node_ids[slot]),
                    "lane": str(graph.lane_ids[priors.lane_ids[slot]]),
                    "x_ego": round(float(priors.positions[slot, 0]), 3),
                    "y_ego": round(float(priors.positions[slot, 1]), 3),
                }
            )
    if args.json:
        print(json.dumps({"filled": len(rows), "slots": retriever.num_priors, "priors": rows}))
        return 0
    print(f"{len(rows)} of {retriever.num_priors} slots filled ({args.strategy}, {args.command})")
    print(f"{'slot':>4}  {'node':>7}  {'x_ego m':>8}  {'y_ego m':>8}  lane")
    for row in rows:
        print(
            f"{row['slot']:>4}  {row['node']:>7}  {row['x_ego']:>8.2f}  {row['y_ego']:>8.2f}  "
            f"{row['lane']}"
        )
    return 0


def _import(args: argparse.Namespace) -> int:
    graph = LaneGraph.from_sumo(resolve_network(args.network)[0])
    bank = import_pickle_bank(
        args.pickle,
        graph,
        trusted=args.trusted,
        map_name=args.map,
        dtype=args.dtype,
        network=args.network,
        unknown_lanes="skip" if args.skip_unknown_lanes else "error",
    )
    bank.save(args.out, overwrite=args.overwrite)
    print(f"imported {bank.num_nodes} nodes x {bank.dim} ({bank.dtype}) -> {args.out}")
    report_unknown_lanes(bank)
    return 0


def report_unknown_lanes(bank: MemoryBank) -> None:
    """Print how many of the pickle's nodes sat on lanes the lane graph lacks (if any)."""
    imperfections = bank.manifest["imperfections"]
    if imperfections.get("unknown_lanes"):
        print(
            f"skipped {imperfections['unknown_lane_nodes']} nodes on "
            f"{imperfections['unknown_lanes']} lanes the lane graph does not have"
        )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (errors print one line and return 2)."""
    args = _parser().parse_args(argv)
    handler = {"build": _build, "info": _info, "query": _query, "import-pickle": _import}
    try:
        return handler[args.action](args)
    except (ValueError, FileNotFoundError, FileExistsError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
