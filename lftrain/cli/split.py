"""``python -m lftrain split``: the 70/15/15 split of a dataset (:func:`lftrain.data.dataset.split_record`)."""

from __future__ import annotations

import argparse
import sys

from lfsim.data.shards import CorruptShardError, open_shard
from lftrain.cli.common import BadInput, check_out
from lftrain.data.shards import shard_files


def add_parser(sub) -> None:
    p = sub.add_parser(
        "split",
        help="record the deterministic 70/15/15 train/val/test split of a dataset",
        description="Assign every sample of the shards to train, val or test by its id "
        "(lftrain.data.dataset.split_of) and write the assignment as JSON.",
    )
    p.add_argument("--data", required=True, metavar="DIR", help="a folder of shards (or one shard)")
    p.add_argument("--seed", type=int, default=0, help="split seed (default 0)")
    p.add_argument("--out", required=True, metavar="SPLIT.json")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lftrain.data.dataset import save_split, split_record  # heavy: torch

    out = check_out(args.out, inputs=(args.data,))
    if not 0 <= args.seed < 2**32:
        raise BadInput(f"--seed must be in [0, 2^32) (got {args.seed})")
    ids: list[int] = []
    for f in shard_files(args.data):
        try:
            with open_shard(f) as r:
                ids += r.ids()
        except CorruptShardError as exc:
            print(f"lftrain split: warning: skipping {exc}", file=sys.stderr)
    rec = split_record(ids, seed=args.seed)
    rec["data"] = str(args.data)
    save_split(out, rec)
    c = rec["counts"]
    print(
        f"lftrain split: {len(set(ids))} samples -> train {c['train']}, val {c['val']}, "
        f"test {c['test']} -> {out}"
    )
    return 0
