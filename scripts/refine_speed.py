"""Time the refine stage of `transcamp bench speed` under several refine settings, alternating.

    python scripts/refine_speed.py --captures fox,roof --variants default,reselect=0 --rounds 2 \
        --out runs/bench/refine-speed.json

Each variant is ``default`` or comma-free ``KEY=VALUE`` pairs joined by ``+`` (e.g.
``reselect=0+views=6``). For every capture, the variants run one after the other, ``--rounds``
times, in one process and one feature cache, so their ms per frame compare on the same machine
state. Priors are the ground truth moved by 0.1 m and 5 deg (``bench.refine_speed``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

from transcamp.bench.refine_speed import format_refine, measure_refine
from transcamp.cliargs import default_capture_data
from transcamp.config import parse_override


def overrides(variant: str) -> dict:
    if variant == "default":
        return {}
    out = {}
    for item in variant.split("+"):
        parts, value = parse_override(item)
        out[".".join(parts)] = value
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--captures", default="fox,roof")
    parser.add_argument("--variants", default="default,reselect=0")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=Path("runs/bench/refine-speed.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    results: dict = {}
    for capture in args.captures.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            for round_ in range(args.rounds):
                for variant in args.variants.split(","):
                    r = measure_refine(capture, args.data or default_capture_data(), Path(tmp) / "cache",
                                       args.repeats, progress=False, refine_overrides=overrides(variant))
                    results.setdefault(capture, {}).setdefault(variant, []).append(r)
                    print(f"[{capture} {variant} round {round_ + 1}] {format_refine(r)}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1, default=str) + "\n")
    for capture, by_variant in results.items():
        for variant, runs in by_variant.items():
            ms = ", ".join(f"{r['ms_per_frame']['median']:.1f}" for r in runs)
            print(f"{capture} {variant}: {ms} ms per frame")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
