"""Shared fixtures: the real captures in ../shared/data, a small synthetic scene and a tiny run on it."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _find_shared_data() -> Path | None:
    for cand in (REPO.parent / "shared" / "data", REPO / ".." / "shared" / "data"):
        if (cand / "README.md").exists():
            return cand.resolve()
    return None


SHARED_DATA = _find_shared_data()


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """One PyTorch thread for the suite: the tensors are small, and on small shared CPUs several
    intra-op threads spin against each other (5-30x slower measured on the 2-core CI machine)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True, scope="session")
def _session_cache(tmp_path_factory):
    """``$TRANSCAMP_CACHE`` of the session (and of the commands it starts): what the suite caches
    by default (network exports of its tiny runs: transcamp.exported) stays out of the user's
    cache, except the backbone exports, made once per machine and linked in."""
    import os

    user = Path(os.environ.get("TRANSCAMP_CACHE") or Path.home() / ".cache" / "transcamp").expanduser()
    (user / "backbones").mkdir(parents=True, exist_ok=True)
    cache = tmp_path_factory.mktemp("cache")
    (cache / "backbones").symlink_to(user / "backbones", target_is_directory=True)
    before = os.environ.get("TRANSCAMP_CACHE")
    os.environ["TRANSCAMP_CACHE"] = str(cache)
    yield cache
    if before is None:
        os.environ.pop("TRANSCAMP_CACHE", None)
    else:
        os.environ["TRANSCAMP_CACHE"] = before


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Root of the real captures (fox, kitti_seq1, 7scenes_sample, poses_only)."""
    if SHARED_DATA is None:
        pytest.skip("../shared/data is absent: scripts/get_data.sh fetches the public captures into it")
    return SHARED_DATA


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory) -> Path:
    """A small synthetic scene in the 7Scenes layout (2 train + 1 test sequence, 24 frames each)."""
    from transcamp.synth import synthesize

    out = tmp_path_factory.mktemp("synth")
    synthesize(out, seed=0, num_sequences=3, frames_per_sequence=24, test_sequences=1)
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, synth_scene) -> Path:
    """The default tiny run on the synthetic scene (``helpers.tiny_run``, trained once per session); a module
    that needs another run defines its own ``run_dir``."""
    from helpers import tiny_run

    return tiny_run(tmp_path_factory, synth_scene)
