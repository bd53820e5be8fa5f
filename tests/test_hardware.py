"""The allocator setting of the CLI (``hardware.keep_freed_memory``), in fresh interpreters."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from transcamp.hardware import MALLOC_ENV, MMAP_THRESHOLD, TRIM_THRESHOLD

CHECK = ("import os; from transcamp.hardware import keep_freed_memory as k; "
         "print(k(), os.environ.get('MALLOC_MMAP_THRESHOLD_'), os.environ.get('MALLOC_TRIM_THRESHOLD_'))")


def _run(env: dict) -> str:
    return subprocess.run([sys.executable, "-c", CHECK], env=env, capture_output=True, text=True,
                          check=True).stdout.split()


@pytest.mark.skipif(platform.system() != "Linux" or not platform.libc_ver()[0] == "glibc", reason="glibc only")
def test_allocator_setting_is_made_once_and_passed_to_spawned_children():
    """On glibc the thresholds are set and written to the environment that spawned workers read
    at start-up; a threshold the user set is left alone and nothing is changed."""
    clean = {k: v for k, v in os.environ.items() if k not in MALLOC_ENV}
    assert _run(clean) == ["True", str(MMAP_THRESHOLD), str(TRIM_THRESHOLD)]
    assert _run(dict(clean, MALLOC_TRIM_THRESHOLD_="1000")) == ["False", "None", "1000"]
