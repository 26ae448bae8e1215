"""``python -m lfsim config``: a config resolved, with every derived quantity."""

from __future__ import annotations

import argparse
import json

from lfsim.camera.config import to_toml
from lfsim.camera.optics import derived_quantities
from lfsim.cli.common import add_config_option, read_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "config",
        help="print a config resolved, with every derived quantity",
        description="Validate a config and print it resolved (defaults filled in) with the derived "
        "optics: s_o, s_i, aperture, f-numbers, sub-image pitch and diameter, n_p, lens and "
        "voxel grids, particles per ppm, depth range, defocus blur at the depth limits.",
    )
    add_config_option(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = read_config(args.config)
    derived = derived_quantities(cfg)
    if args.json:
        print(json.dumps({"config_toml": to_toml(cfg), "derived": derived}, indent=2))
        return 0
    print(f"# resolved config: {cfg.source}")
    print(to_toml(cfg))
    print("# derived quantities (docs/conventions.md)")
    width = max(len(k) for k in derived)
    for key, value in derived.items():
        print(f"{key:<{width}}  {_text(value)}")
    return 0


def _text(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return "  ".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in value)
    return str(value)
