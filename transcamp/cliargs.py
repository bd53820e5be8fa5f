"""Parsers for command-line values shared by several commands (one error message each)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from transcamp.config import parse_override
from transcamp.config_keys import DEFAULTS
from transcamp.errors import TransCampError


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """``"341x256"`` -> ``(341, 256)``; at least 32x32."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise TransCampError(f"{option} {text!r}: expected WxH, e.g. 341x256") from None
    if w < 32 or h < 32:
        raise TransCampError(f"{option} {text!r}: at least 32x32")
    return w, h


def default_capture_data() -> Path:
    """Where the benchmark captures are: ``data/`` in the working directory (where
    ``scripts/get_data.sh`` puts them), else a ``shared/data`` folder beside the checkout."""
    candidates = (Path.cwd() / "data", Path.cwd() / ".." / "shared" / "data",
                  Path(__file__).resolve().parents[2] / "shared" / "data")
    for cand in candidates:
        if (cand / "fox").exists() or (cand / "kitti_seq1").exists():
            return cand.resolve()
    return candidates[0]


def add_refine_arguments(parser, help_text: str) -> None:
    """``--refine`` and ``--refine-set KEY=VALUE`` (eval and localize)."""
    parser.add_argument("--refine", action="store_true", help=help_text)
    parser.add_argument("--refine-set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one refine setting of the run for this command (implies --refine; "
                             "repeatable), e.g. --refine-set views=8 --refine-set window=false")


@dataclass(frozen=True)
class RefineRequest:
    """Refine the predictions against the run's map, with ``settings`` overriding the run's
    ``refine`` section (``--refine-set``; empty: the run's own). No request is ``None``."""

    settings: dict = field(default_factory=dict)

    @classmethod
    def of(cls, value: RefineRequest | bool | None) -> RefineRequest | None:
        """A request from what a library caller passes: a request, True (the run's settings), or False / None."""
        if value is None or value is False:
            return None
        return cls() if value is True else value


def refine_request(args) -> RefineRequest | None:
    """What ``--refine`` / ``--refine-set`` ask for (None: no refinement)."""
    if not args.refine_set:
        return RefineRequest() if args.refine else None
    known = DEFAULTS["refine"]
    out = {}
    for text in args.refine_set:
        parts, value = parse_override(text[len("refine."):] if text.startswith("refine.") else text)
        if len(parts) != 1 or parts[0] not in known:
            raise TransCampError(f"--refine-set {text!r}: unknown refine setting (known: {', '.join(sorted(known))})")
        out[parts[0]] = value
    return RefineRequest(out)


def add_correction_arguments(parser) -> None:
    """``--correction-scale S`` and ``--correction-threshold T`` (eval and localize): an anchored
    run's ``model.correction_scale`` / ``correction_threshold`` for this command."""
    parser.add_argument("--correction-scale", type=float, default=None, metavar="S",
                        help="anchored runs: add S (0-1) times the learned correction to the geometric start "
                             "(default: the run's model.correction_scale; 0: the start alone)")
    parser.add_argument("--correction-threshold", type=float, default=None, metavar="T",
                        help="anchored runs: drop corrections whose shift is below T, shorten the rest by T "
                             "(normalised units; default: the run's model.correction_threshold)")


def correction_request(args) -> dict:
    """What ``--correction-scale`` / ``--correction-threshold`` ask for (``Run.set_correction``'s arguments)."""
    return {"scale": args.correction_scale, "threshold": args.correction_threshold}
