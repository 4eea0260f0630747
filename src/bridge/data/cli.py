"""``bridge data validate | info | stats | convert | label-support``: look at, convert and label demonstration files."""

from __future__ import annotations

import argparse
import sys


class _LabelDefaults:
    """The values of ``bridge.data.support_labels.DEFAULTS`` for the help text (a test keeps them equal);
    written out so that building the parser does not import numpy and zarr."""

    on_n, off_n, min_s, merge_s, pad_before_s, pad_after_s = 10.0, 5.0, 1.0, 0.5, 4.0, 0.0


_LABEL_DEFAULTS = _LabelDefaults()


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

    LD = _LABEL_DEFAULTS
    p = sub.add_parser("label-support", help="label support segments from the desired-observed gap (no clutch)",
                       description="Label each teleop frame support where the force the impedance controller "
                                   "exerts, ||K_trans (desired - observed position)||, rises above --on N (until it "
                                   "falls below --off N), and write DST: a copy of SRC with support_label replaced, "
                                   "or with --segments one support episode per labelled segment. Where SRC has a "
                                   "ground-truth support_label, precision / recall / F1 against it are printed.")
    p.add_argument("src", metavar="SRC")
    p.add_argument("dst", metavar="DST")
    p.add_argument("--on", type=float, default=None, metavar="N",
                   help=f"force (N) at which a segment starts (default {LD.on_n:g})")
    p.add_argument("--off", type=float, default=None, metavar="N",
                   help=f"force (N) below which it ends (default: half of --on, {LD.off_n:g} with the default --on)")
    p.add_argument("--min-s", type=float, default=None, metavar="S",
                   help=f"drop segments shorter than this (s, default {LD.min_s:g})")
    p.add_argument("--merge-s", type=float, default=None, metavar="S",
                   help=f"join segments separated by less than this (s, default {LD.merge_s:g})")
    p.add_argument("--pad-s", default=None, metavar="S|BEFORE,AFTER",
                   help="widen each segment by S seconds on both sides, or by BEFORE,AFTER seconds (default "
                        f"{LD.pad_before_s:g},{LD.pad_after_s:g}: the sim's phases start seconds before the push; "
                        "0 where the load builds with the phase, e.g. pulley)")
    p.add_argument("--stiffness", default=None, metavar="N[,N,N]",
                   help="translational stiffness (N/m) for episodes whose metadata has none")
    p.add_argument("--segments", action="store_true",
                   help="write one role=support episode per segment (desired actions kept) instead of labels")
    p.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    p.add_argument("--json", dest="json_out", metavar="FILE", help="also write the report (scores, segments) as JSON")
    p.set_defaults(func=_label_support)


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


def _numbers(text: str, flag: str, counts: tuple[int, ...]) -> list[float]:
    from bridge.errors import ConfigError

    try:
        values = [float(v) for v in str(text).split(",")]
    except ValueError:
        values = []
    if len(values) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise ConfigError(f"{flag} {text!r}: expected {want} comma-separated number(s)")
    return values


def _label_support(args: argparse.Namespace) -> int:
    from bridge.atomic_io import write_json_atomic
    from bridge.data.support_labels import DEFAULTS, LabelParams, label_buffer

    d = DEFAULTS
    pad = _numbers(args.pad_s, "--pad-s", (1, 2)) if args.pad_s is not None else [d.pad_before_s, d.pad_after_s]
    on = d.on_n if args.on is None else args.on
    off = args.off if args.off is not None else on * d.off_n / d.on_n
    params = LabelParams(on_n=on, off_n=off, min_s=d.min_s if args.min_s is None else args.min_s,
                         merge_s=d.merge_s if args.merge_s is None else args.merge_s,
                         pad_before_s=pad[0], pad_after_s=pad[-1])
    stiffness = _numbers(args.stiffness, "--stiffness", (1, 3)) if args.stiffness is not None else None
    report = label_buffer(args.src, args.dst, params, stiffness=stiffness, as_segments=args.segments,
                          overwrite=args.overwrite)
    print(f"{args.src}: {report['episodes']} episodes, {report['segments']} support segments "
          f"({report['frames_labelled']} of {report['frames']} frames; on {params.on_n:g} N, off {params.off_n:g} N, "
          f"min {params.min_s:g} s, merge {params.merge_s:g} s, pad {params.pad_before_s:g}/{params.pad_after_s:g} s)")
    sc = report["score"]
    if sc is None:
        print(f"{args.src}: no ground-truth support_label to score against")
    else:
        print(f"{args.src}: against its support_label: precision {sc['precision']:.3f} recall {sc['recall']:.3f} "
              f"F1 {sc['f1']:.3f} ({sc['frames_scored']} frames scored)")
    what = "support episodes, one per segment" if args.segments else "episodes with gap labels"
    print(f"wrote {args.dst} ({report['episodes_written']} {what})")
    if args.json_out:
        write_json_atomic(args.json_out, report)
    return 0
