"""Train/test split protocols.

Official splits come from the readers (7Scenes TrainSplit.txt, Cambridge dataset_*.txt,
RobotCar LOOP/FULL lists). Sets without one use the every-k-th protocol of the
benchmark captures (docs/design.md, "Splits"): in each sequence, frames at positions k-1, 2k-1, ... (capture
order) are test, the rest train (fox: k=4, kitti_seq1: k=5). ``split_every`` forces it on any set.
"""

from __future__ import annotations

from pathlib import Path

from transcamp.datasets.common import read_lines
from transcamp.datasets.frame import Frame
from transcamp.errors import TransCampError


def every_kth(frames: list[Frame], k: int) -> list[Frame]:
    """Assign ``split`` in place by the every-k-th protocol (per sequence, sorted by index)."""
    if int(k) != k or k < 2:
        raise TransCampError(f"--split-every must be an integer >= 2, got {k}")
    by_seq: dict[str, list[Frame]] = {}
    for f in frames:
        by_seq.setdefault(f.sequence, []).append(f)
    for seq_frames in by_seq.values():
        for pos, f in enumerate(sorted(seq_frames, key=lambda f: f.index)):
            f.split = "test" if pos % k == k - 1 else "train"
    return frames


def read_sequence_entries(path: Path) -> list[tuple[int, str]]:
    """``(line number, name)`` listed one per line (``#`` comments and blank lines ignored)."""
    lines = read_lines(path, "split file")
    entries = [(i, ln.split("#", 1)[0].strip()) for i, ln in enumerate(lines, 1)]
    entries = [(i, n) for i, n in entries if n]
    if not entries:
        raise TransCampError(f"split file {path} lists no sequences")
    return entries


def read_sequence_list(path: Path) -> list[str]:
    """Names listed one per line (``#`` comments and blank lines ignored)."""
    return [n for _, n in read_sequence_entries(path)]


def check_disjoint(listed: dict[str, dict[str, str]]) -> None:
    """Raise when a name is in two splits; ``listed`` maps split -> {name: where it is listed}."""
    seen: dict[str, tuple[str, str]] = {}
    for split, names in listed.items():
        for name, source in names.items():
            if name in seen and seen[name][0] != split:
                raise TransCampError(f"{source}: {name} is in the {split} split but also in the {seen[name][0]} "
                                     f"split ({seen[name][1]}); a sequence or image belongs to one split")
            seen.setdefault(name, (split, source))


def check_sequences_exist(listed: dict[str, list[str]], available: set[str], source: str) -> None:
    """Raise naming the split and the missing sequence when a split lists one that is not on disk."""
    for split, names in listed.items():
        missing = [n for n in names if n not in available]
        if missing:
            raise TransCampError(
                f"{source}: the {split} split names sequence(s) {', '.join(missing)} that are not on disk "
                f"(found: {', '.join(sorted(available)) or 'none'})")
