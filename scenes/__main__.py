"""Command line: `python -m scenes generate | build-bank | info` (see --help of each)."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from cluster import add_worker_flags, options_from
from memory_bank.bank import Imperfections
from memory_bank.numbers import number_arg
from roads.networks import resolve_network
from scenes.generate import EGO_SAMPLING, SplitConfig, generate_splits
from scenes.observation import ObservationConfig
from scenes.split import open_split
from scenes.statistics import split_statistics
from scenes.street_view import build_bank


def _per_split(flag: str, values: list, count: int) -> list:
    """One value per split: `values` given once (shared) or once per split."""
    if len(values) == 1:
        return values * count
    if len(values) != count:
        raise ValueError(
            f"--{flag}: {len(values)} values for {count} splits; give one (shared by all) "
            "or one per --split, in the same order"
        )
    return values


def _generate(args: argparse.Namespace) -> int:
    count = len(args.split)
    if len(args.out) != count:
        raise ValueError(
            f"{count} --split name(s) and {len(args.out)} --out folder(s): give one --out per split"
        )
    windows = [tuple(w) for w in args.window] if args.window else [SplitConfig.window_s]
    seeds = _per_split("seed", args.seed, count)
    tokens = _per_split("tokens", args.tokens, count)
    windows = _per_split("window", windows, count)
    workers = options_from(args)
    configs = [
        SplitConfig(
            split=name,
            seed=seed,
            tokens=size,
            two_stage=args.two_stage,
            window_s=(float(window[0]), float(window[1])),
            insert_rate_per_s=args.rate,
            vehicles_per_lane_km=(
                None if args.vehicles_per_lane_km <= 0 else args.vehicles_per_lane_km
            ),
            ego_sampling=args.ego_sampling,
            stage2_per_group=args.stage2_per_group,
            max_agents=args.max_agents,
            observation=ObservationConfig(
                size=args.size, range_m=args.range, vehicle_speed=args.vehicle_speed
            ),
        )
        for name, seed, size, window in zip(args.split, seeds, tokens, windows, strict=True)
    ]
    outs = generate_splits(
        args.network,
        list(zip(configs, args.out, strict=True)),
        workers=workers,
        progress=not args.quiet,
        overwrite=args.overwrite,
        chunk_size=args.chunk_size,
    )
    for out in outs:
        split = open_split(out)
        if not args.quiet:
            print(f"{out}: {len(split)} tokens, counts {json.dumps(split.manifest['counts'])}")
    return 0


def _build_bank(args: argparse.Namespace) -> int:
    name = resolve_network(args.network)[1]
    build_bank(
        args.network,
        args.out,
        spacing=args.spacing,
        size=args.size,
        drift=args.drift,
        dtype=args.dtype,
        batch_size=args.batch_size,
        imperfections=Imperfections(
            missing_rate=args.missing_rate,
            duplicate_rate=args.duplicate_rate,
            position_noise=args.position_noise,
            seed=args.seed,
        ),
        seed=args.seed,
        overwrite=args.overwrite,
        progress=not args.quiet,
        workers=options_from(args),
    )
    if not args.quiet:
        print(f"memory bank of {name} written to {args.out}")
    return 0


def _info(args: argparse.Namespace) -> int:
    split = open_split(args.directory, verify="full" if args.verify else "size")
    manifest = dict(split.manifest)
    for bulky in ("files", "source_index"):
        manifest.pop(bulky, None)
    if "filter" in manifest:  # per-token verdicts: counts are shown, the lists stay on disk
        manifest["filter"] = {
            k: v for k, v in manifest["filter"].items() if k not in ("kept", "dropped", "scores")
        }
    if "over_time" in manifest.get("traffic_run", {}):
        manifest["traffic_run"] = {
            k: v for k, v in manifest["traffic_run"].items() if k != "over_time"
        }
    manifest["statistics"] = split_statistics(split)
    print(json.dumps(manifest, indent=2, sort_keys=True))
    return 0


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="python -m scenes", description=__doc__)
    commands = top.add_subparsers(dest="command", required=True)

    g = commands.add_parser(
        "generate",
        help="simulate SUMO traffic and write one split (resumable, seeded)",
        description="Simulate SUMO traffic on a network and write one split of tokens: "
        "manifest.json plus memory-mappable .npy arrays. Rerunning with the same arguments "
        "resumes an interrupted run; the same seed gives byte-identical files.",
    )
    g.add_argument(
        "--network",
        default="berlin",
        help="'berlin' (the OSM Berlin network shipped with SUMO) or a .net.xml(.gz) path",
    )
    g.add_argument(
        "--split",
        required=True,
        nargs="+",
        help="split name recorded in the manifest; several names make several splits "
        "(one simulation each, run at once with --workers), each with its own --out",
    )
    g.add_argument(
        "--seed",
        type=number_arg(int, low=0),
        nargs="+",
        default=[0],
        help="seed of traffic, token choice, perturbations (one, or one per split)",
    )
    g.add_argument(
        "--tokens",
        type=number_arg(int, low=1),
        nargs="+",
        required=True,
        help="number of tokens (one, or one per split); with --two-stage the number of "
        "stage-1 entries (each adds its predecessor and 2 x --stage2-per-group stage-2 tokens)",
    )
    g.add_argument(
        "--two-stage",
        action="store_true",
        help="navhard-like: stage-2 tokens from perturbed ego starts at t = 4 s",
    )
    g.add_argument(
        "--stage2-per-group",
        type=number_arg(int, low=1),
        default=4,
        help="perturbed stage-2 starts per entry (default 4)",
    )
    g.add_argument(
        "--window",
        type=number_arg(float, low=1.5),
        nargs=2,
        action="append",
        metavar=("START", "END"),
        help="simulation seconds allowed for t = 0 (default 20 140); once, or once per split "
        "in --split order; use different windows or seeds for different splits",
    )
    g.add_argument(
        "--rate",
        type=number_arg(float, low=0),
        default=1.5,
        help="vehicle departures per second (1.5)",
    )
    g.add_argument(
        "--vehicles-per-lane-km",
        type=number_arg(float, low=0),
        default=SplitConfig.vehicles_per_lane_km,
        help="demand cap: trips wait while the network holds this many vehicles per km of "
        f"lanes ({SplitConfig.vehicles_per_lane_km}); 0 = no cap",
    )
    g.add_argument(
        "--ego-sampling",
        choices=EGO_SAMPLING,
        default=SplitConfig.ego_sampling,
        help="moving: draw pieces of log by the share of frames their ego moves (default); "
        "uniform: all alike (waits at red lights included)",
    )
    g.add_argument(
        "--max-agents", type=number_arg(int, low=1), default=32, help="agent slots per token (32)"
    )
    g.add_argument(
        "--size", type=number_arg(int, low=8), default=64, help="observation size in pixels (64)"
    )
    g.add_argument(
        "--range",
        type=number_arg(float, low=0, low_open=True),
        default=32.0,
        help="sensor range in metres (32)",
    )
    g.add_argument(
        "--vehicle-speed",
        action="store_true",
        help="draw each vehicle in a colour that says its speed (as a tracker would give "
        "it); default: one colour, no motion in the frame",
    )
    g.add_argument(
        "--out", required=True, nargs="+", help="output directory of each split, in --split order"
    )
    g.add_argument("--overwrite", action="store_true", help="replace a split made with other args")
    g.add_argument(
        "--chunk-size",
        type=number_arg(int, low=1),
        default=128,
        help="tokens per resumable chunk (128); output does not depend on it",
    )
    g.add_argument("--quiet", action="store_true", help="no progress bars")
    add_worker_flags(g)  # several splits at once (a split is one simulation: one task)
    g.set_defaults(run=_generate)

    b = commands.add_parser(
        "build-bank",
        help="render street views of a network and build its memory bank",
        description="Render a street view at every bank node (every --spacing m along every "
        "lane), encode it with the frozen random-feature encoder, and write the bank through "
        "memory_bank (resumable).",
    )
    b.add_argument("--network", default="berlin", help="'berlin' or a .net.xml(.gz) path")
    b.add_argument("--out", required=True, help="bank directory")
    b.add_argument(
        "--spacing",
        type=number_arg(float, low=0, low_open=True),
        default=5.0,
        help="metres between nodes (5)",
    )
    b.add_argument(
        "--size", type=number_arg(int, low=8), default=64, help="street-view image size (64)"
    )
    b.add_argument(
        "--drift",
        type=number_arg(float, low=0),
        default=0.1,
        help="appearance drift between capture and drive, 0 = none (0.1)",
    )
    b.add_argument(
        "--missing-rate",
        type=number_arg(float, low=0, high=1, high_open=True),
        default=0.0,
        help="share of nodes without image",
    )
    b.add_argument(
        "--duplicate-rate",
        type=number_arg(float, low=0, high=1, high_open=True),
        default=0.0,
        help="share of nodes sharing the previous node's capture",
    )
    b.add_argument(
        "--position-noise",
        type=number_arg(float, low=0),
        default=0.0,
        help="node position error (m)",
    )
    b.add_argument("--dtype", default="float32", choices=("float32", "float16", "int8"))
    b.add_argument(
        "--batch-size",
        type=number_arg(int, low=1),
        default=256,
        help="images per render/encode call",
    )
    b.add_argument(
        "--seed", type=number_arg(int, low=0), default=0, help="seed of drift and imperfections"
    )
    b.add_argument("--overwrite", action="store_true", help="replace an existing bank")
    b.add_argument("--quiet", action="store_true", help="no progress bars")
    add_worker_flags(b)
    b.set_defaults(run=_build_bank)

    i = commands.add_parser(
        "info",
        help="print a split's manifest (without the file list) and its statistics: share of "
        "stopped-ego tokens, tokens per command, distinct places",
    )
    i.add_argument("directory", type=pathlib.Path)
    i.add_argument("--verify", action="store_true", help="check every file's sha256")
    i.set_defaults(run=_info)
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.run(args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
