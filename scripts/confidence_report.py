"""How well the per-frame confidence tells right from wrong, from eval folders (their ``per_frame.csv``).

    python scripts/confidence_report.py [--capture NAME | --translation T --rotation-deg R] EVAL_DIR ... > report.json

For each folder: the frames, the share the confidence flags (``ok=0``), and how many of the frames it
passes lie within the level (a capture spec's ``recall:`` with ``--capture``, else ``--translation`` and
``--rotation-deg``). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from transcamp.bench.captures import load_spec
from transcamp.errors import TransCampError


def report(folder: Path, translation: float, rotation_deg: float) -> dict:
    """The figures of one eval folder at the level (``translation``, ``rotation_deg``)."""
    path = folder / "per_frame.csv"
    if not path.is_file():
        raise TransCampError(f"{folder}: no per_frame.csv (an eval folder of `transcamp eval`?)")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or "ok" not in rows[0]:
        raise TransCampError(f"{path}: no confidence column 'ok': evaluate the run again with this version")
    within = [float(r["translation_error"]) <= translation and float(r["rotation_error_deg"]) <= rotation_deg
              for r in rows]
    ok = [r["ok"] == "1" for r in rows]
    passed = sum(ok)
    good = sum(o and w for o, w in zip(ok, within))
    return {"eval": str(folder), "frames": len(rows), "flagged": len(rows) - passed,
            "flagged_share": (len(rows) - passed) / len(rows), "passed": passed, "passed_within": good,
            "passed_within_share": good / passed if passed else None, "all_within": sum(within),
            "flagged_within": sum(w and not o for o, w in zip(ok, within)),
            "level": {"translation": translation, "rotation_deg": rotation_deg}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("evals", nargs="+", type=Path, metavar="EVAL_DIR")
    parser.add_argument("--capture", help="a capture spec (name or file) whose recall: is the level")
    parser.add_argument("--translation", type=float, help="level: translation error (the data's units)")
    parser.add_argument("--rotation-deg", type=float, help="level: rotation error (degrees)")
    args = parser.parse_args(argv)
    try:
        if args.capture is not None:
            spec = load_spec(args.capture)
            level = (spec.recall.translation, spec.recall.rotation_deg)
        elif args.translation is not None and args.rotation_deg is not None:
            level = (args.translation, args.rotation_deg)
        else:
            raise TransCampError("give --capture NAME, or --translation T and --rotation-deg R")
        out = {"capture": args.capture, "evals": [report(f, *level) for f in args.evals]}
    except TransCampError as exc:
        print(f"confidence_report: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
