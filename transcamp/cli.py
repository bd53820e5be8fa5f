"""The ``transcamp`` command line.

Each sub-command lives in its own module, which defines ``configure_parser(parser)`` and
``run(args) -> int``. Modules are imported only when their command runs, so ``transcamp --help``
answers at once and each command loads only what it needs.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from transcamp import __version__
from transcamp.errors import TransCampError
from transcamp.hardware import keep_freed_memory

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "score": ("transcamp.score", "score a poses file against ground truth"),
    "convert": ("transcamp.convert", "rewrite another project's pose output as a poses file"),
    "info": ("transcamp.info", "summarise a dataset on disk as JSON"),
    "synth": ("transcamp.synth", "render the built-in synthetic scene (7Scenes layout)"),
    "prepare": ("transcamp.graph.prepare", "extract features and matches for a split and cache them"),
    "train": ("transcamp.training.loop", "train a model (any variant) from a YAML config"),
    "pretrain": ("transcamp.pretrain", "pretrain on many synthetic rooms (for train --init-from)"),
    "eval": ("transcamp.evaluate", "evaluate a trained run on a split"),
    "localize": ("transcamp.localize", "predict poses of new images or a video"),
    "export": ("transcamp.export", "export a trained model to TorchScript or ONNX"),
    "demo": ("transcamp.demo", "the whole pipeline on the synthetic scene"),
    "bench": ("transcamp.bench", "benchmarks: speed, graph, accuracy, scale"),
}


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="transcamp",
        description="TransCamP graph-transformer camera relocalization.",
        epilog="Commands:\n" + "\n".join(f"  {n:<10} {h}" for n, (_, h) in COMMANDS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"transcamp {__version__}")
    parser.add_argument("command", nargs="?", choices=list(COMMANDS), metavar="COMMAND")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    if not argv or argv[0] not in COMMANDS:
        args, _ = top.parse_known_args(argv)
        top.print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    name = argv[0]
    module_name, help_text = COMMANDS[name]
    keep_freed_memory()
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"transcamp {name}", description=help_text)
    module.configure_parser(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except TransCampError as exc:
        print(f"transcamp {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"transcamp {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
