"""The ``transcamp`` command line.

Each sub-command lives in its own module, which defines ``configure_parser(parser)`` and
``run(args) -> int``. Modules are imported only when their command runs, so ``transcamp --help``
answers at once and each command loads only what it needs.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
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
    "map": ("transcamp.mapping", "from a capture to a localizer: presets chosen on a validation split, then trained"),
    "pretrain": ("transcamp.pretrain", "pretrain on many synthetic rooms (for train --init-from)"),
    "eval": ("transcamp.evaluate", "evaluate a trained run on a split"),
    "localize": ("transcamp.localize", "predict poses of new images or a video"),
    "serve": ("transcamp.serve", "an HTTP localization service on a trained run (docs/serve.md)"),
    "export": ("transcamp.export", "export a trained model to TorchScript or ONNX"),
    "demo": ("transcamp.demo", "the whole pipeline on the synthetic scene"),
    "view": ("transcamp.view", "one offline HTML page: the map, the cameras and the localizations in 3D"),
    "bench": ("transcamp.bench", "benchmarks: speed, graph, accuracy, scale, serve"),
}


# errors that only a write gives, and what to do about them
WRITE_HINTS = {errno.ENOSPC: "free space, or choose another --out", errno.EDQUOT: "free space, or choose another --out",
               errno.EFBIG: "the file system takes no file this large: choose another --out",
               errno.EROFS: "a read-only file system: choose another --out"}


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
    """Run one command; its errors become one line on stderr and exit status 2 (130 when interrupted).

    A ``TransCampError`` is printed as it is, and an ``OSError`` (a full disk, a folder not
    writable) as the file it names (:func:`disk_error`). When the reader of the output goes away
    (``transcamp info ... | head``) the command stops quietly with status 141, as Unix tools do.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    name = argv[0] if argv and argv[0] in COMMANDS else None
    prefix = f"transcamp {name}" if name else "transcamp"
    try:
        code = _run(name, argv)
        sys.stdout.flush()  # (a closed pipe shows here, not as a traceback at exit)
        return code
    except TransCampError as exc:
        print(f"{prefix}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        _silence_stdout()
        return 141  # 128 + SIGPIPE: what a shell reports for a Unix tool whose reader left
    except OSError as exc:
        print(f"{prefix}: error: {disk_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130


def _run(name: str | None, argv: list[str]) -> int:
    top = _top_parser()
    if name is None:
        top.parse_known_args(argv)
        top.print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    module_name, help_text = COMMANDS[name]
    keep_freed_memory()
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"transcamp {name}", description=help_text)
    module.configure_parser(parser)
    args = parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


def disk_error(exc: OSError) -> str:
    """An ``OSError`` as one line naming its file and what to do, e.g. ``cannot write runs/x/checkpoint.pt:
    No space left on device (free space, or choose another --out)``."""
    what = exc.strerror or str(exc) or type(exc).__name__
    if exc.filename is None:
        return what
    hint = WRITE_HINTS.get(exc.errno or 0)
    return f"cannot write {exc.filename}: {what} ({hint})" if hint else f"{exc.filename}: {what}"


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit raises no second BrokenPipeError."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # (stdout without a file descriptor: nothing to flush at exit)
        pass


if __name__ == "__main__":
    sys.exit(main())
