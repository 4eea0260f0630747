"""``bridge data validate | info | stats | convert``: look at and convert demonstration files."""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    data = subparsers.add_parser("data", help="inspect, validate, summarise and convert demonstration datasets",
                                 description="Demonstration datasets (UMI dataset.zarr[.zip] replay buffers).")
    sub = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    data.set_defaults(func=lambda args: (data.print_help(), 0)[1])

    p = sub.add_parser("validate", help="check datasets; one line per problem, exit 2 if any")
    p.add_argument("paths", nargs="+", metavar="PATH")
    p.add_argument("--max-problems", type=int, default=1000, help="stop after this many problems per file")
    p.set_defaults(func=_validate)

    p = sub.add_parser("info", help="keys, shapes, dtypes, codecs and episodes of a dataset")
    p.add_argument("path", metavar="PATH")
    p.add_argument("--episodes", action="store_true", help="list every episode's length and metadata")
    p.set_defaults(func=_info)

    p = sub.add_parser("stats", help="demos per role, support temporal/distance %% (Table 1), durations, path lengths")
    p.add_argument("paths", nargs="+", metavar="PATH")
    p.add_argument("--json", dest="json_out", metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=_stats)

    p = sub.add_parser("convert", help="convert between UMI zarr and LeRobotDataset v3 (or re-encode a zarr)",
                       description="--to lerobot: replay buffer -> LeRobotDataset v3.  --to umi: LeRobot v3 -> replay "
                                   "buffer, or a replay buffer -> a new one with --image-codec (e.g. JpegXl -> blosc).")
    p.add_argument("src", metavar="SRC")
    p.add_argument("dst", metavar="DST")
    p.add_argument("--to", required=True, choices=("lerobot", "umi"), help="target format")
    p.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    p.add_argument("--repo-id", default=None, help="LeRobot repo id to record (default: DST's name)")
    p.add_argument("--image-codec", default="blosc", choices=("blosc", "jpegxl"),
                   help="image compression of a --to umi output (blosc: fast to decode; jpegxl: small)")
    p.set_defaults(func=_convert)


def _validate(args: argparse.Namespace) -> int:
    from bridge.data.validate import validate

    n = 0
    for path in args.paths:
        problems = validate(path, max_problems=args.max_problems)
        for pr in problems:
            print(pr)
        n += len(problems)
        if not problems:
            print(f"{path}: ok", file=sys.stderr)
    if n:
        print(f"{n} problem(s) found", file=sys.stderr)
        return 2
    return 0


def _info(args: argparse.Namespace) -> int:
    from bridge.data.dataset_stats import info_text

    print(info_text(args.path, episodes=args.episodes))
    return 0


def _stats(args: argparse.Namespace) -> int:
    import json

    from bridge.data.dataset_stats import compute_stats, format_stats

    stats = compute_stats(args.paths)
    print(format_stats(stats))
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(stats, f, indent=2)
    return 0


def _convert(args: argparse.Namespace) -> int:
    from bridge.data import convert

    if args.to == "lerobot":
        out = convert.umi_to_lerobot(args.src, args.dst, overwrite=args.overwrite, repo_id=args.repo_id)
    else:
        out = convert.to_umi(args.src, args.dst, overwrite=args.overwrite, image_codec=args.image_codec)
    print(out)
    return 0
