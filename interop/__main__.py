"""``python -m interop export-gpkg | import-gpkg | import-bank | export-navsim | import-navsim |
navsim-scores``: nuPlan maps and NAVSIM logs in both directions, and NAVSIM-shaped scores."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from collections.abc import Sequence

import numpy as np

from interop.navsim_logs import export_navsim, import_navsim, navsim_tokens
from interop.nuplan_map import NUPLAN_LOCATIONS, read_lane_graph, read_roadmap, write_gpkg
from memory_bank.cli import report_unknown_lanes
from memory_bank.importers import import_pickle_bank
from roads.networks import resolve_network
from roads.roadmap import RoadMap


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m interop",
        description="Read and write nuPlan GeoPackage maps and NAVSIM logs; write scores as "
        "NAVSIM's run_pdm_score does. nuplan-devkit and navsim are not needed.",
    )
    commands = parser.add_subparsers(dest="action", required=True)

    export_gpkg = commands.add_parser(
        "export-gpkg",
        help="write a SUMO network as a nuPlan maps root",
        description="Write <map-root>/nuplan-maps-v1.0.json and <map-root>/<name>/<version>/"
        "map.gpkg with the layers nuplan-devkit's map API reads.",
    )
    export_gpkg.add_argument(
        "--network",
        default="berlin",
        help="'berlin' (the OSM Berlin network inside eclipse-sumo) or a SUMO .net.xml",
    )
    export_gpkg.add_argument("--map-root", required=True, type=pathlib.Path)
    export_gpkg.add_argument("--map-name", required=True, help="location name, e.g. berlin")
    export_gpkg.add_argument(
        "--crs",
        default=None,
        help="projected metric CRS (default: from the network's UTM "
        "projection; required for unprojected netgenerate grids)",
    )
    export_gpkg.add_argument("--version", default="1.0", help="map version folder")
    export_gpkg.add_argument(
        "--all-nuplan-locations",
        action="store_true",
        help="also list the map under the other three nuPlan location "
        "names (nuplan-devkit opens all four when it starts)",
    )
    export_gpkg.add_argument("--overwrite", action="store_true")
    export_gpkg.add_argument("--quiet", action="store_true", help="no progress bar")

    import_gpkg = commands.add_parser(
        "import-gpkg",
        help="read a nuPlan GeoPackage and print what it holds",
        description="Read a nuPlan map (maps root + name, or a .gpkg path) into our lane graph "
        "and road map and print a summary.",
    )
    import_gpkg.add_argument(
        "--map-root",
        required=True,
        type=pathlib.Path,
        help="NUPLAN_MAPS_ROOT, or the path of a map.gpkg",
    )
    import_gpkg.add_argument("--map-name", default=None, help="e.g. us-ma-boston")
    import_gpkg.add_argument(
        "--ids",
        choices=("auto", "nuplan", "source"),
        default="auto",
        help="nuplan: nuPlan lane ids; source: the SUMO lanes of a file "
        "written by export-gpkg; auto: source when present",
    )
    import_gpkg.add_argument("--json", action="store_true", help="print the summary as JSON")

    bank = commands.add_parser(
        "import-bank",
        help="convert the authors' pickle bank onto a nuPlan map",
        description="Convert the release bank (pickle: map -> lane -> node -> {x, y, embedding,"
        " ...}, nuPlan lane ids, nuPlan x, y) to our bank folder on the lanes of a "
        "nuPlan GeoPackage. Unpickling runs code: --trusted is required.",
    )
    bank.add_argument("pickle", type=pathlib.Path)
    bank.add_argument("--map-root", required=True, type=pathlib.Path)
    bank.add_argument("--map-name", default=None)
    bank.add_argument("--map", default=None, help="map name inside the pickle")
    bank.add_argument("--out", required=True, type=pathlib.Path, help="bank folder")
    bank.add_argument("--dtype", choices=("float32", "float16", "int8"), default="float32")
    bank.add_argument(
        "--skip-unknown-lanes",
        action="store_true",
        help="drop (and report) nodes on lanes the map lacks instead of failing",
    )
    bank.add_argument(
        "--trusted", action="store_true", help="confirm the pickle comes from a source you trust"
    )
    bank.add_argument("--overwrite", action="store_true")

    export_navsim = commands.add_parser(
        "export-navsim",
        help="write a split as a NAVSIM dataset",
        description="Write <out>/maps (nuPlan maps root), <out>/navsim_logs/<split>/*.pkl (one "
        "log per token) and <out>/scene_filter/<split>.yaml.",
    )
    export_navsim.add_argument(
        "--split", required=True, type=pathlib.Path, help="split folder (python -m scenes generate)"
    )
    export_navsim.add_argument("--out", required=True, type=pathlib.Path)
    export_navsim.add_argument("--map-name", required=True, help="map_location of the logs")
    export_navsim.add_argument("--crs", default=None, help="as for export-gpkg")
    export_navsim.add_argument(
        "--all-nuplan-locations",
        action="store_true",
        help="as for export-gpkg (for NAVSIM's own tools, whose map "
        "name must be one of the four nuPlan locations)",
    )
    export_navsim.add_argument("--overwrite", action="store_true")
    export_navsim.add_argument("--quiet", action="store_true", help="no progress bar")

    import_navsim = commands.add_parser(
        "import-navsim",
        help="read NAVSIM logs into a split",
        description="Read navsim_logs/<split>/*.pkl and their nuPlan map into our split folder;"
        " observations are rendered from the annotations and the map (a privileged "
        "bird's-eye raster, not a camera). Unpickling runs code: --trusted.",
    )
    import_navsim.add_argument(
        "--logs", required=True, type=pathlib.Path, help="navsim_logs/<split> folder"
    )
    import_navsim.add_argument(
        "--map-root",
        required=True,
        type=pathlib.Path,
        help="NUPLAN_MAPS_ROOT holding the logs' map_location",
    )
    import_navsim.add_argument("--out", required=True, type=pathlib.Path, help="split folder")
    import_navsim.add_argument("--split-name", default=None)
    import_navsim.add_argument(
        "--future-frames", type=int, default=8, help="future frames of a scene (8 = 4 s at 2 Hz)"
    )
    import_navsim.add_argument(
        "--frame-interval",
        type=int,
        default=1,
        help="frames between scene starts (NAVSIM SceneFilter)",
    )
    import_navsim.add_argument(
        "--synthetic-scenes",
        type=pathlib.Path,
        default=None,
        help="two-stage splits (navhard): the synthetic_scene_pickles "
        "folder (needs --two-stage-mapping)",
    )
    import_navsim.add_argument(
        "--two-stage-mapping",
        type=pathlib.Path,
        default=None,
        help="the split config whose reactive_all_mapping links the "
        "synthetic scenes to the original ones (navsim/planning/"
        "script/config/common/train_test_split/<split>.yaml)",
    )
    import_navsim.add_argument(
        "--trusted",
        action="store_true",
        help="confirm the logs (and synthetic scenes) come from a source you trust",
    )
    import_navsim.add_argument("--overwrite", action="store_true")
    import_navsim.add_argument("--quiet", action="store_true", help="no progress bar")

    scores = commands.add_parser(
        "navsim-scores",
        help="score a planner or a reference on a split, NAVSIM's CSV",
        description="Score a trained planner (--checkpoint), the human log or PDM-Closed on "
        "a split with our EPDMS scorer and write the CSV run_pdm_score writes "
        "(rows named by NAVSIM tokens) and its final lines.",
    )
    scores.add_argument("--split", required=True, type=pathlib.Path)
    planner = scores.add_mutually_exclusive_group()
    planner.add_argument(
        "--checkpoint",
        type=pathlib.Path,
        default=None,
        metavar="WORKDIR",
        help="training workdir (train/main.py) of the planner to score",
    )
    planner.add_argument(
        "--reference",
        choices=("human", "pdm-closed"),
        default=None,
        help="score a reference instead (default: human, when no --checkpoint)",
    )
    scores.add_argument(
        "--bank", type=pathlib.Path, default=None, help="memory bank folder (planners with priors)"
    )
    scores.add_argument("--batch-size", type=int, default=32, help="planner batch size")
    scores.add_argument("--out", required=True, type=pathlib.Path, help="CSV file")
    scores.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _export_gpkg(args: argparse.Namespace) -> int:
    roadmap = RoadMap.from_sumo(resolve_network(args.network)[0])
    path = write_gpkg(
        roadmap,
        args.map_root,
        args.map_name,
        crs=args.crs,
        version=args.version,
        overwrite=args.overwrite,
        progress=not args.quiet,
        aliases=NUPLAN_LOCATIONS if args.all_nuplan_locations else (),
    )
    print(f"wrote {roadmap.graph.num_lanes} lanes of {roadmap.source} -> {path}")
    return 0


def _import_gpkg(args: argparse.Namespace) -> int:
    roadmap = read_roadmap(args.map_root, args.map_name, ids=args.ids)
    graph = roadmap.graph
    summary = {
        "source": roadmap.source,
        "lanes": int((~graph.is_connector).sum()),
        "lane_connectors": int(graph.is_connector.sum()),
        "roadblocks": int((~roadmap.roadblock_is_connector).sum()),
        "roadblock_connectors": int(roadmap.roadblock_is_connector.sum()),
        "intersections": len(roadmap.intersection_ids),
        "crosswalks": len(roadmap.crosswalk_ids),
        "stop_lines": len(roadmap.stop_line_polygons),
        "light_links": len(roadmap.light_links),
        "lane_length_km": round(float(graph.lane_length.sum()) / 1000, 3),
        "projection": roadmap.projection,
        "net_offset_m": [float(v) for v in np.asarray(roadmap.net_offset)],
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    width = max(len(k) for k in summary)
    for key, value in summary.items():
        print(f"{key:<{width}}  {value}")
    return 0


def _import_bank(args: argparse.Namespace) -> int:
    if not args.trusted:  # before reading the map: say it first, do nothing expensive
        raise ValueError(
            f"refusing to unpickle {args.pickle}: pickle files can run arbitrary "
            "code; pass --trusted only for a file from a source you trust"
        )
    graph = read_lane_graph(args.map_root, args.map_name, ids="nuplan")
    bank = import_pickle_bank(
        args.pickle,
        graph,
        trusted=True,
        map_name=args.map,
        dtype=args.dtype,
        xy_offset=graph.net_offset,
        network=str(args.map_root) + (f":{args.map_name}" if args.map_name else ""),
        unknown_lanes="skip" if args.skip_unknown_lanes else "error",
    )
    bank.save(args.out, overwrite=args.overwrite)
    print(
        f"imported {bank.num_nodes} nodes x {bank.dim} ({bank.dtype}) onto {graph.num_lanes} "
        f"lanes of {graph.source} -> {args.out}"
    )
    report_unknown_lanes(bank)
    return 0


def _export_navsim(args: argparse.Namespace) -> int:
    info = export_navsim(
        args.split,
        args.out,
        map_name=args.map_name,
        crs=args.crs,
        overwrite=args.overwrite,
        progress=not args.quiet,
        all_nuplan_locations=args.all_nuplan_locations,
    )
    print(
        f"wrote {info['tokens']} logs ({info['scored']} scored tokens) -> {info['logs']}; "
        f"map {info['map']}; scene filter {info['scene_filter']}"
    )
    return 0


def _import_navsim(args: argparse.Namespace) -> int:
    split = import_navsim(
        args.logs,
        args.map_root,
        args.out,
        trusted=args.trusted,
        split_name=args.split_name,
        future_frames=args.future_frames,
        frame_interval=args.frame_interval,
        synthetic_scenes=args.synthetic_scenes,
        two_stage_mapping=args.two_stage_mapping,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(
        f"imported {len(split)} tokens ({split.manifest['counts']['scored']} scored) -> "
        f"{split.directory}"
    )
    return 0


def _navsim_scores(args: argparse.Namespace) -> int:
    # The scorer and JAX, for this command only: eval.scoring (scipy), eval.runner and
    # interop.navsim_scores add ~5 s and train.predict (JAX) ~4-11 s to the import of
    # `python -m interop` (python -X importtime, load ~7); the map and log commands do not
    # need them.
    from eval.report import HUMAN_LOG, PDM_CLOSED
    from eval.runner import (
        ScoredSplit,
        plan_split,
        reference_plans,
        score_plans,
        two_stage_groups,
    )
    from eval.scoring import two_stage
    from interop.navsim_scores import one_stage_table, summary_text, two_stage_table, write_table
    from train.predict import load_planner

    if args.batch_size < 1:
        raise ValueError(f"--batch-size {args.batch_size} must be >= 1")
    if args.bank is not None and args.checkpoint is None:
        raise ValueError("--bank is for a planner with priors; pass it with --checkpoint")
    # The planner is restored (and its bank checked) before the split's expensive preparation.
    planner = load_planner(args.checkpoint) if args.checkpoint is not None else None
    if planner is not None and planner.use_priors and args.bank is None:
        raise ValueError(
            f"planner {planner.config.name!r} ({args.checkpoint}) uses priors: "
            "pass its memory bank (--bank DIR)"
        )
    scored = ScoredSplit.open(args.split, progress=not args.quiet)
    if planner is not None:  # eval/epdms.py's path: plan_split, then the same scoring
        poses = plan_split(
            planner, scored, bank_dir=args.bank, batch_size=args.batch_size, progress=not args.quiet
        ).poses
    else:
        which = PDM_CLOSED if args.reference == "pdm-closed" else HUMAN_LOG
        poses = reference_plans(scored, which)
    rows = score_plans(scored, poses, progress=not args.quiet)
    tokens = navsim_tokens(scored.split)
    keep = [int(i) for i in scored.scored]
    if scored.two_stage:
        stage = np.asarray(scored.split.arrays["stage"])
        combined = two_stage(two_stage_groups(scored, rows))
        table = two_stage_table(
            [rows[i] for i in keep],
            [tokens[i] for i in keep],
            [int(stage[i]) for i in keep],
            combined,
        )
    else:
        combined = None
        table = one_stage_table([rows[i] for i in keep], [tokens[i] for i in keep])
    path = write_table(args.out, table)
    print(summary_text([rows[i] for i in keep], csv_path=path, two_stage_score=combined))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (errors print one line and return 2)."""
    args = _parser().parse_args(argv)
    handler = {
        "export-gpkg": _export_gpkg,
        "import-gpkg": _import_gpkg,
        "import-bank": _import_bank,
        "export-navsim": _export_navsim,
        "import-navsim": _import_navsim,
        "navsim-scores": _navsim_scores,
    }
    try:
        return handler[args.action](args)
    except (ValueError, FileNotFoundError, FileExistsError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
