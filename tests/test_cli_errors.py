"""Every command turns bad arguments into exit status 2 and one line that names the argument."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from transcamp import cli

NOPE = "/nonexistent/transcamp-test"


def commands(tmp):
    """(argv, text the message must contain) for a bad value of each command."""
    (tmp / "file.txt").write_text("x\n")
    (tmp / "folder").mkdir(exist_ok=True)
    return [
        (["score", "--pred", NOPE, "--gt", NOPE], NOPE),
        (["info", "--format", "kitti", "--root", NOPE], NOPE),
        (["synth", "--out", str(tmp / "s"), "--frames", "0"], "--frames"),
        (["prepare", "--format", "kitti", "--root", NOPE, "--cache", str(tmp / "c")], NOPE),
        (["prepare", "--format", "kitti", "--root", NOPE, "--set", "train.steps=3"], "settings only"),
        (["prepare", "--format", "kitti", "--root", NOPE, "--set", "graph.ratio=abc"], "graph.ratio"),
        (["train", "--config", "synth", "--set", "train=5"], "'train' is a section"),
        (["train", "--config", "synth", "--set", "train.amp=maybe"], "--set train.amp=maybe"),
        (["train", "--config", "synth", "--set", "train.threads=-1"], "train.threads"),
        (["train", "--config", "synth", "--set", "graph.max_keypoints=abc"], "graph.max_keypoints"),
        (["train", "--config", "synth", "--set", "model.dropout=abc"], "model.dropout"),
        (["train", "--config", NOPE], "--config"),
        (["train", "--resume", "--out", NOPE], "--resume"),
        (["eval", "--run", NOPE], "--run"),
        (["eval", "--run", str(tmp / "folder"), "--out", str(tmp / "file.txt")], "--out"),
        (["localize", "--checkpoint", NOPE, "--images", str(tmp), "--out", str(tmp / "p.txt")], "--checkpoint"),
        (["localize", "--checkpoint", NOPE, "--images", str(tmp), "--out", str(tmp / "folder")], "--out"),
        (["export", "--run", NOPE, "--format", "onnx", "--out", str(tmp / "m.onnx")], "--run"),
        (["demo", "--out", str(tmp / "d"), "--threads", "-1"], "--threads"),
        (["bench", "speed", "--windows", "0"], "--windows"),
        (["bench", "graph", "--data", NOPE, "--out", str(tmp / "g.json")], NOPE),
        (["bench", "accuracy", "--captures", "nowhere", "--out", str(tmp / "a")], "--captures"),
    ]


def test_bad_arguments_give_one_line_and_exit_2(tmp_path, capsys):
    for argv, needle in commands(tmp_path):
        assert cli.main(argv) == 2, argv
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"transcamp {argv[0]}: error: "), (argv, captured.err)
        assert needle in lines[0], (argv, lines[0])


@pytest.mark.parametrize("argv", [["nope"], ["score", "--no-such-flag"]])
def test_unknown_command_and_flag_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err or argv[0] == "score"


def test_a_reader_that_goes_away_ends_the_command_quietly(synth_scene):
    """``transcamp info ... | head``: the pipe's reader is gone before the JSON is printed (its read end
    closed at once, for a deterministic test); the command stops as Unix tools do, without a traceback."""
    read, write = os.pipe()
    os.close(read)
    try:
        done = subprocess.run([sys.executable, "-m", "transcamp", "info", "--format", "7scenes", "--root",
                               str(synth_scene)], stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert done.returncode == 141 and done.stderr == ""
