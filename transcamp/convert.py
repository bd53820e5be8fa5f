"""``transcamp convert``: rewrite another project's pose output in this project's poses format.

Reads ``--in`` as its project writes it (``--format``, default ``auto``; see
:mod:`transcamp.formats`) and writes ``name tx ty tz qw qx qy qz`` (camera-to-world, w-first)
to ``--out`` atomically, with a comment naming the source and its convention. The same readers
serve ``transcamp score``, so a converted file scores exactly as the original. An existing
``--out`` is replaced only when it is a poses file (``--force``: any file but ``--in``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from transcamp.formats import AUTO, FORMAT_CHOICES, FORMATS, read_table
from transcamp.io import check_output, files_of
from transcamp.posefile import POSE_FIELDS, POSES_FILE, write_poses


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--in", dest="input", metavar="PATH", required=True, type=Path,
                        help="pose file or folder, as the other project wrote it")
    parser.add_argument("--format", default=AUTO, choices=FORMAT_CHOICES,
                        help="format of --in (default: auto, when only one fits)")
    parser.add_argument("--out", required=True, type=Path,
                        help=f"poses file to write: `{POSE_FIELDS}` (camera-to-world, w-first)")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out that is not a poses file (never --in itself)")


def run(args: argparse.Namespace) -> int:
    out = check_output(args.out, "--out", POSES_FILE, files_of(args.input), args.force)
    table, fmt = read_table(args.input, args.format, option="--format")
    for w in table.warnings:
        print(f"transcamp convert: warning: {w}", file=sys.stderr)
    comment = (f"converted by transcamp convert from {args.input}\n"
               f"read as {fmt}: {FORMATS[fmt].layout}, {FORMATS[fmt].convention}")
    write_poses(out, table.names, table.q, table.t, comment=comment)
    print(f"transcamp convert: wrote {len(table)} poses to {out} (read {args.input} as {fmt})")
    return 0
