"""`transcamp bench KIND`: benchmarks that write their results to a file (never timed tests).

Each kind is a module of this package with ``configure_parser(parser)`` and ``run(args)``.
"""

from __future__ import annotations

import argparse
import importlib

KINDS = {
    "speed": ("transcamp.bench.speed", "inference frames/s and peak memory per variant and window size"),
    "graph": ("transcamp.bench.graph", "cost of feature extraction and matching on real images"),
    "accuracy": ("transcamp.bench.accuracy", "every variant trained and evaluated on the real captures"),
    "scale": ("transcamp.bench.scale", "time, memory and cache size per stage at 1k-4k frames, and their growth"),
    "serve": ("transcamp.bench.serve", "throughput, latency and memory of `transcamp serve` under 1-16 clients"),
}


def configure_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="kind", required=True, metavar="KIND")
    for name, (module_name, help_text) in KINDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        module = importlib.import_module(module_name)
        module.configure_parser(p)
        p.set_defaults(_bench_run=module.run)


def run(args: argparse.Namespace) -> int:
    return int(args._bench_run(args) or 0)
