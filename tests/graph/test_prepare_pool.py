"""prepare in a process pool: the same cache as the serial path, the same resume after an interruption."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from transcamp.datasets import load_dataset
from transcamp.errors import TransCampError
from transcamp.graph import workers as gc
from transcamp.graph.cache import GraphCache, GraphSettings, select_pairs

SETTINGS = GraphSettings(long_side=320, max_keypoints=256, two_view=True, corr_per_edge=8)


@pytest.fixture(scope="module")
def frames(synth_scene):
    return load_dataset("7scenes", synth_scene).split("train")[:6]


def contents(folder) -> dict:
    """Every npz of a cache folder: file name -> arrays (the measured ``seconds`` left out)."""
    out = {}
    for path in sorted(folder.glob("*.npz")):
        with np.load(path) as z:
            out[path.name] = {k: z[k] for k in z.files if k != "seconds"}
    return out


def prepare(frames, folder, workers, callback=None):
    cache = GraphCache(folder, SETTINGS)
    pairs = select_pairs(frames, "temporal", 2)
    cache.prepare(frames, [], progress=False, workers=workers, callback=callback)
    cache.prepare(frames, pairs, progress=False, workers=workers, callback=callback)
    return cache


def test_pool_writes_the_serial_cache(frames, tmp_path):
    seen = {1: [], 2: []}
    serial = prepare(frames, tmp_path / "serial", 1, lambda kind, key: seen[1].append((kind, key)))
    pooled = prepare(frames, tmp_path / "pool", 2, lambda kind, key: seen[2].append((kind, key)))
    assert serial.last_run["workers"] == 1 and pooled.last_run["workers"] == 2
    assert seen[1] == seen[2] and len(seen[1]) == len(frames) + 9
    for a, b in ((serial.feature_dir, pooled.feature_dir), (serial.match_dir, pooled.match_dir)):
        ca, cb = contents(a), contents(b)
        assert ca.keys() == cb.keys() and ca
        for name in ca:
            assert ca[name].keys() == cb[name].keys()
            for key in ca[name]:
                np.testing.assert_array_equal(ca[name][key], cb[name][key], err_msg=f"{name}: {key}")
    names = [f.name for f in frames]
    assert np.array_equal(serial.graph(names[:3]).scores, pooled.graph(names[:3]).scores)


def test_pool_interrupt_leaves_only_what_the_callbacks_saw(frames, tmp_path):
    seen = []

    def boom(kind, key):
        seen.append(kind)
        if seen.count("pair") == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        prepare(frames, tmp_path, 2, boom)
    cache = GraphCache(tmp_path, SETTINGS)
    assert len(list(cache.match_dir.glob("*.npz"))) == 3 and not list(tmp_path.rglob("*.tmp"))
    again = prepare(frames, tmp_path, 2)
    assert again.last_run["features_computed"] == 0 and again.last_run["pairs_computed"] == 9 - 3


def test_worker_errors_reach_the_caller(frames, tmp_path):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not an image")
    bad = [frames[0], type(frames[0])(**{**vars(frames[1]), "name": "broken.png", "image": broken})]
    with pytest.raises(TransCampError, match="broken.png"):
        GraphCache(tmp_path / "c", SETTINGS).prepare(bad, [], progress=False, workers=2)


def test_worker_count(monkeypatch):
    monkeypatch.delenv(gc.ENV_WORKERS, raising=False)
    assert gc.resolve_workers(3) == 3 and gc.resolve_workers(None) >= 1
    monkeypatch.setenv(gc.ENV_WORKERS, "1")
    assert gc.resolve_workers(None) == 1
    monkeypatch.setenv(gc.ENV_WORKERS, "two")
    with pytest.raises(TransCampError, match=gc.ENV_WORKERS):
        gc.resolve_workers(None)
    assert gc.worker_pool(1) is None


def test_fork_with_a_dropped_runtime_session_does_not_hang():
    """A runtime session left to the garbage collector must not be freed in a worker (it would wait forever)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    script = textwrap.dedent("""
        import gc, io, warnings
        import numpy as np, torch
        from transcamp.graph import workers as cache
        from transcamp.model.runtime import RuntimeBackbone
        warnings.simplefilter("ignore")
        class Tiny(torch.nn.Module):
            def forward(self, x):
                return x.permute(0, 3, 1, 2).float().mean(dim=(2, 3))
        buf = io.BytesIO()
        torch.onnx.export(Tiny(), torch.zeros(1, 8, 8, 3, dtype=torch.uint8), buf, input_names=["images"],
                          dynamo=False)
        gc.disable()
        holder = {"rt": RuntimeBackbone("onnxruntime", buf.getvalue(), 2)}
        holder["self"] = holder
        holder["rt"](np.zeros((1, 8, 8, 3), np.uint8))
        del holder
        pool = cache.worker_pool(2)
        gc.enable()
        pool.apply(gc.collect, ())
        print("ok")
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-2000:]


def test_a_damaged_feature_file_a_worker_reads_is_computed_again(frames, tmp_path, capsys):
    """A feature file found damaged in a worker process (the matching reads it there) is deleted
    with a warning naming it, computed again by the parent, and the matching resumes: the cache
    is the serial one."""
    serial = prepare(frames, tmp_path / "serial", 1)
    cache = GraphCache(tmp_path / "pool", SETTINGS, frames=frames)
    cache.prepare(frames, [], progress=False, workers=2)
    victim = cache.feature_path(frames[2].name)
    victim.write_bytes(victim.read_bytes()[:-64])
    capsys.readouterr()
    pooled = prepare(frames, tmp_path / "pool", 2)
    assert f"transcamp: warning: {victim.absolute()}: damaged cache file" in capsys.readouterr().err
    for a, b in ((serial.feature_dir, pooled.feature_dir), (serial.match_dir, pooled.match_dir)):
        ca, cb = contents(a), contents(b)
        assert ca.keys() == cb.keys()
        assert all(np.array_equal(ca[n][k], cb[n][k]) for n in ca for k in ca[n])
