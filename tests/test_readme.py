"""The README's commands run as written, so the README cannot drift from the Makefile and the CLI.

The quick start's `make` targets are resolved with `make -n` and the demo's recipe runs with
``--fast``; the own-capture blocks (`transcamp map` then `localize`, and the path by hand) run on the
synthetic test scene with tiny budgets passed through ``$TRANSCAMP_SETS``, the one hook the README
leaves for them.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import copy_test_images, tiny_overrides

from transcamp.posefile import read_poses

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
VENV = Path(sys.prefix)


def shell_blocks(section: str, count: int = 1) -> list[list[str]]:
    """The commands of each of the ``count`` ```bash blocks of the README's ``## section`` (comments dropped)."""
    text = README.read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(section)}\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert match, f"README.md has no '## {section}' section"
    blocks = re.findall(r"^```bash\n(.*?)^```", match.group(1), flags=re.M | re.S)
    assert len(blocks) == count, f"README.md, {section}: expected {count} bash block(s), found {len(blocks)}"
    lines = ([ln.split("#", 1)[0].strip() for ln in block.splitlines()] for block in blocks)
    return [[ln for ln in block if ln] for block in lines]


def own_capture(tmp_path: Path, scene: Path, commands: list[str], sets: list[str]) -> subprocess.CompletedProcess:
    """Run ``commands`` in ``tmp_path`` as the README has them, on ``scene`` with 4 of its test images in
    ``new_images/`` and ``sets`` in ``$TRANSCAMP_SETS``; the run must succeed."""
    (tmp_path / "new_images").mkdir()
    copy_test_images(tmp_path / "new_images", scene, 4)
    out = run("\n".join(commands), tmp_path, DATA=str(scene), FORMAT="7scenes", TRANSCAMP_SETS=" ".join(sets))
    assert out.returncode == 0, out.stderr[-2000:]
    return out


def assert_poses_of_new_images(tmp_path: Path) -> None:
    table = read_poses(tmp_path / "new_poses.txt")
    assert sorted(table.names) == sorted(p.name for p in (tmp_path / "new_images").iterdir())
    assert table.q.shape == (4, 4) and table.t.shape == (4, 3)


def test_readme_stays_under_150_lines():
    assert len(README.read_text(encoding="utf-8").splitlines()) < 150


def make_recipe(target: str) -> list[str]:
    """What `make TARGET` runs, without running it (the venv's stamp taken as up to date)."""
    out = subprocess.run(["make", "-n", "-s", "-o", str(VENV / ".installed"), f"VENV={VENV}", target],
                         cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, f"make {target}: {out.stderr.strip()}"
    return [ln for ln in out.stdout.splitlines() if ln.strip()]


def run(command: str, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    environ = {**os.environ, "PATH": f"{VENV / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}", **env}
    return subprocess.run(["bash", "-euo", "pipefail", "-c", command], cwd=cwd, env=environ,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_quick_start_runs_the_demo_and_names_the_test_targets(tmp_path):
    (commands,) = shell_blocks("Quick start")
    assert commands == ["make demo", "make test"]
    assert any("pytest" in ln for ln in make_recipe("test"))
    assert any("pytest" in ln for ln in make_recipe("test-fast"))
    (demo,) = make_recipe("demo")
    assert " demo " in f"{demo} "
    out = run(f"{demo} --fast --quiet", tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    header = next(ln for ln in out.stdout.splitlines() if "posenet" in ln and "retrieval" in ln)
    assert header.split() == ["transcamp", "posenet", "retrieval", "transcamp+refine"]
    assert "beats posenet" in out.stdout and "beats retrieval" in out.stdout
    assert (tmp_path / "runs" / "demo" / "table.txt").is_file()


def test_own_capture_maps_then_localizes_with_refinement_and_no_intrinsics(synth_scene, tmp_path):
    commands = shell_blocks("Your own capture", 2)[0]
    assert [shlex.split(c)[:2] for c in commands] == [["transcamp", "map"], ["transcamp", "localize"]]
    assert "--refine" in shlex.split(commands[1]) and "--intrinsics" not in commands[1]
    tiny = [o for o in tiny_overrides(synth_scene, tmp_path / "cache")
            if not o.startswith(("data.", "train.steps", "train.device", "model.anchor"))]
    sets = ["--config", "synth", "--steps", "4", "--device", "cpu", "--quiet", *(f"--set {o}" for o in tiny)]
    out = own_capture(tmp_path, synth_scene, commands, sets)
    assert "chosen: " in out.stdout
    run_dir = tmp_path / "runs" / "mine"
    assert (run_dir / "checkpoint.pt").is_file() and (run_dir / "choice.json").is_file()
    assert_poses_of_new_images(tmp_path)
    assert (tmp_path / "new_poses_refine.csv").is_file()   # refined with the training views' camera


def test_own_capture_by_hand_trains_evaluates_and_localizes(synth_scene, tmp_path):
    commands = shell_blocks("Your own capture", 2)[1]
    assert [shlex.split(c)[:2] for c in commands] == [["transcamp", "info"], ["transcamp", "train"],
                                                     ["transcamp", "eval"], ["transcamp", "localize"]]
    sets = [f"--set {o}" for o in tiny_overrides(synth_scene, tmp_path / "cache") if not o.startswith("data.root=")]
    out = own_capture(tmp_path, synth_scene, commands, sets)
    assert '"units": "m"' in out.stdout
    run_dir = tmp_path / "runs" / "by-hand"
    assert (run_dir / "checkpoint.pt").is_file()
    assert (run_dir / "eval-test" / "metrics.json").is_file()
    assert_poses_of_new_images(tmp_path)


def test_a_packaged_config_without_its_data_names_data_root_and_the_fix(tmp_path):
    out = run("transcamp train --config fox --out runs/fox", tmp_path)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1
    assert "data.root: no folder" in out.stderr and "--set data.root=PATH" in out.stderr
    assert "scripts/get_data.sh" in out.stderr
