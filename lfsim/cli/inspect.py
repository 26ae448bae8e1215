"""``python -m lfsim inspect``: summarise and verify shards (:mod:`lfsim.tools.inspect`)."""

from __future__ import annotations

import argparse

from lfsim.tools.inspect import inspect_path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise and verify a shard (or a folder of shards)",
        description="Print a shard's samples, concentrations, particle counts and config, verify "
        "it, and with --png save a picture of one sample (whole raw image and a zoom on a few lenses).",
    )
    p.add_argument("path", metavar="PATH", help="a shard file or a folder of shards")
    p.add_argument("--png", metavar="FILE.png", help="picture of a sample")
    p.add_argument(
        "--sample", type=int, metavar="ID", help="which sample to picture (default: the first)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return inspect_path(args.path, png=args.png, sample=args.sample)
