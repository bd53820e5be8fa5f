"""The README's commands run as written, so the README cannot drift from the Makefile and the CLI.

The quick start's `make` targets are resolved with `make -n` and the demo's recipe runs with
``--fast``; the own-capture block runs on the synthetic test scene with tiny budgets passed through
``$TRANSCAMP_SETS``, the one hook the README leaves for it.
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

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
VENV = Path(sys.prefix)


def shell_block(section: str) -> list[str]:
    """The commands of the ```bash block of the README's ``## section`` (comments dropped)."""
    text = README.read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(section)}\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert match, f"README.md has no '## {section}' section"
    blocks = re.findall(r"^```bash\n(.*?)^```", match.group(1), flags=re.M | re.S)
    assert len(blocks) == 1, f"README.md, {section}: expected one bash block, found {len(blocks)}"
    lines = (ln.split("#", 1)[0].strip() for ln in blocks[0].splitlines())
    return [ln for ln in lines if ln]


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
    commands = shell_block("Quick start")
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


def test_own_capture_block_trains_evaluates_and_localizes(synth_scene, tmp_path):
    commands = shell_block("Your own capture")
    assert [shlex.split(c)[:2] for c in commands] == [["transcamp", "info"], ["transcamp", "train"],
                                                     ["transcamp", "eval"], ["transcamp", "localize"]]
    sets = [o for o in tiny_overrides(synth_scene, tmp_path / "cache") if not o.startswith("data.root=")]
    (tmp_path / "new_images").mkdir()
    copy_test_images(tmp_path / "new_images", synth_scene, 4)
    out = run("\n".join(commands), tmp_path, DATA=str(synth_scene), FORMAT="7scenes",
              TRANSCAMP_SETS=" ".join(f"--set {o}" for o in sets))
    assert out.returncode == 0, out.stderr[-2000:]
    assert '"units": "m"' in out.stdout
    assert (tmp_path / "runs" / "mine" / "checkpoint.pt").is_file()
    assert (tmp_path / "runs" / "mine" / "eval-test" / "metrics.json").is_file()
    poses = [ln.split() for ln in (tmp_path / "new_poses.txt").read_text().splitlines() if not ln.startswith("#")]
    assert sorted(p[0] for p in poses) == sorted(p.name for p in (tmp_path / "new_images").iterdir())
    assert all(len(p) == 8 for p in poses)


def test_a_packaged_config_without_its_data_names_data_root_and_the_fix(tmp_path):
    out = run("transcamp train --config fox --out runs/fox", tmp_path)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1
    assert "data.root: no folder" in out.stderr and "--set data.root=PATH" in out.stderr
    assert "scripts/get_data.sh" in out.stderr
