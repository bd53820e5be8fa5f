"""Damaged cache files: each reader rebuilds what it cannot read back as written, or names the file.

The caches of a few synthetic training frames (features, matches, statistics, the map and its
pairs, embedding shards) are built once per module; an example copies them, damages one file
(cut short, bytes flipped, emptied, random bytes, an object array, another dtype or shape, an
array left out, JSON of another structure) and runs again everything that reads them. Either the
result equals the undamaged one (the file was deleted with a warning naming it and computed
again, or the damage touched nothing that is read), or one TransCampError names the file; never
another exception, never another result.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_predict import FakeEncoder

from transcamp.datasets import load_dataset
from transcamp.embeddings import compute_embeddings
from transcamp.errors import TransCampError
from transcamp.graph.cache import GraphSettings
from transcamp.graph.prepare import prepare_frames
from transcamp.refine import RefineSettings, SceneMap, build_map
from transcamp.refine.map import MAP_ARRAYS

GRAPH = GraphSettings(long_side=200, max_keypoints=160, two_view=True, corr_per_edge=8)
MAP = RefineSettings(map_neighbours=4)
TIMED = ("last_run", "cache", "seconds_per_image", "seconds_per_pair", "seconds_total")
FILES = {  # kind of cache file -> where its files are, under the cache folder of the frames
    "features": "graph/features-*/*.npz", "matches": "graph/matches-*/*.npz", "stats": "graph/stats/*.json",
    "map": "graph/map-*/map-*.npz", "map pairs": "graph/map-*/pairs/*.npz", "embeddings": "embeddings/*/shard-*.npz",
}
DAMAGE = ("truncate", "flip", "empty", "random", "object", "dtype", "shape", "drop")
OTHER_DTYPE = {"f4": "f8", "f8": "f4", "i4": "i8", "i8": "i4", "u1": "i2"}
SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def outcome(frames, folder: Path) -> dict:
    """What the caches under ``folder`` give: summaries, windows, keypoints, map, embeddings."""
    cache = prepare_frames(frames, folder / "graph", GRAPH, k=2, progress=False, workers=1)
    names = [f.name for f in frames]
    smap = build_map(frames, cache, MAP, progress=False)
    return {
        "summary": {k: v for k, v in cache.summary.items() if k not in TIMED},
        "stats": {k: v for k, v in cache.stats(frames, cache.pairs).items() if k not in TIMED},
        "graphs": [cache.graph(names[i:i + 3]) for i in range(len(names) - 2)],
        "keypoints": [cache.keypoints(n) for n in names],
        "map": {k: getattr(smap, k) for k in ("names", *MAP_ARRAYS)},
        "embeddings": compute_embeddings(frames, folder, "fake", "w", 64, encoder=FakeEncoder(), progress=False),
    }


def assert_same(got: dict, want: dict) -> None:
    assert got["summary"] == want["summary"] and got["stats"] == want["stats"]
    assert all(g.equals(w) for g, w in zip(got["graphs"], want["graphs"], strict=True))
    for g, w in zip(got["keypoints"], want["keypoints"], strict=True):
        assert g.size == w.size and g.scale == w.scale
        assert all(np.array_equal(getattr(g, k), getattr(w, k)) for k in ("xy", "desc", "response"))
    assert got["map"]["names"] == want["map"]["names"]
    for k in MAP_ARRAYS:
        np.testing.assert_allclose(got["map"][k], want["map"][k], rtol=1e-9, atol=1e-9, err_msg=k)
    assert torch.equal(got["embeddings"], want["embeddings"])


@pytest.fixture(scope="module")
def template(synth_scene, tmp_path_factory):
    """Frames, their caches in a folder, and what those give undamaged."""
    frames = load_dataset("7scenes", synth_scene).split("train")[:6]
    folder = tmp_path_factory.mktemp("damage-template")
    want = outcome(frames, folder)
    files = {kind: sorted(p.relative_to(folder) for p in folder.glob(pattern)) for kind, pattern in FILES.items()}
    assert all(files.values()), files
    return frames, folder, files, want


def _rewritten(data: bytes, draw, kind: str, json_file: bool) -> bytes:
    """The file's arrays (or JSON) rewritten whole, valid as a file but not as the cache's."""
    if json_file:
        wrong = draw(st.sampled_from(([], {}, "text", None, {"value": {}}, [1, 2])))
        if draw(st.booleans()):   # (a digest that fits: only the structure is wrong)
            wrong = {"sha256": hashlib.sha256(json.dumps(wrong).encode()).hexdigest(), "value": wrong}
        return json.dumps(wrong).encode()
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    key = draw(st.sampled_from(sorted(arrays)))
    arr = arrays[key]
    if kind == "object":
        arrays[key] = np.array([None, arr.tolist()], dtype=object)
    elif kind == "dtype":
        arrays[key] = arr.astype(OTHER_DTYPE.get(arr.dtype.str[1:], "S"))
    elif kind == "shape":
        arrays[key] = arr[None]
    else:
        del arrays[key]
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@st.composite
def damaged(draw, data: bytes, json_file: bool) -> bytes:
    """A damaged version of a cache file's bytes ``data``."""
    kind = draw(st.sampled_from(DAMAGE))
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    if kind == "empty":
        return b""
    if kind == "random":
        return draw(st.binary(min_size=1, max_size=4096))
    if kind == "flip":
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 4))):
            out[draw(st.integers(0, len(out) - 1))] ^= draw(st.integers(1, 255))
        return bytes(out)
    return _rewritten(data, draw, kind, json_file)


def run_on_copy(template, kind: str, index: int, damage) -> tuple[Path, dict | TransCampError]:
    """A copy of the caches with one file damaged, and what they give now (or the error)."""
    frames, folder, files, _ = template
    with tempfile.TemporaryDirectory(prefix="damage-") as tmp:
        copy = Path(tmp) / "caches"
        shutil.copytree(folder, copy)
        victim = copy / files[kind][index % len(files[kind])]
        victim.write_bytes(damage(victim.read_bytes()))
        if kind == "map pairs":  # (the pairs are read while the map is built)
            next(copy.glob(FILES["map"])).unlink()
        try:
            return victim, outcome(frames, copy)
        except TransCampError as exc:
            return victim, exc


@SETTINGS
@given(data=st.data(), kind=st.sampled_from(tuple(FILES)), index=st.integers(0, 1000))
def test_damaged_cache_files_are_rebuilt_or_named(template, capsys, data, kind, index):
    capsys.readouterr()
    victim, got = run_on_copy(template, kind, index,
                              lambda raw: data.draw(damaged(raw, victim_is_json(kind)), label="damaged"))
    if isinstance(got, TransCampError):
        assert str(victim) in str(got) and "delete it" in str(got) and "\n" not in str(got)
    else:
        assert_same(got, template[3])
    warned = [line for line in capsys.readouterr().err.splitlines() if "damaged cache file" in line]
    assert all(line.startswith(f"transcamp: warning: {victim}: damaged cache file (") for line in warned), warned
    assert len(warned) <= 1


def victim_is_json(kind: str) -> bool:
    return FILES[kind].endswith(".json")


@pytest.mark.parametrize("kind, damage", [
    ("matches", lambda raw: b""),                                          # EOFError before
    ("features", lambda raw: raw[: len(raw) // 2]),                        # BadZipFile before
    ("matches", lambda raw: object_array(raw, "idx")),                     # ValueError before
    ("map", lambda raw: raw[: len(raw) // 2]),                             # BadZipFile before
    ("embeddings", lambda raw: raw[:-40]),                                 # silently skipped, left there before
    ("stats", lambda raw: raw.replace(b'"num_edges": ', b'"num_edges": 1')),  # read back as it was before
])
def test_the_reported_damage_is_rebuilt_with_one_warning(template, capsys, kind, damage):
    """The damage a probe met: each file is deleted with one warning line naming it, built again,
    and everything reads as before."""
    capsys.readouterr()
    victim, got = run_on_copy(template, kind, 0, damage)
    assert not isinstance(got, TransCampError), got
    assert_same(got, template[3])
    warned = [line for line in capsys.readouterr().err.splitlines() if "damaged cache file" in line]
    assert len(warned) == 1 and warned[0].startswith(f"transcamp: warning: {victim}: damaged cache file ("), warned


def object_array(raw: bytes, key: str) -> bytes:
    with np.load(io.BytesIO(raw)) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[key] = np.array([None, 1], dtype=object)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def test_a_damaged_map_loaded_by_path_is_named_in_one_line(template, tmp_path):
    """:meth:`SceneMap.load` of a damaged map (nothing to rebuild it from): one TransCampError
    naming the file and saying to delete it."""
    frames, folder, files, _ = template
    path = tmp_path / "map.npz"
    path.write_bytes((folder / files["map"][0]).read_bytes()[:-200])
    with pytest.raises(TransCampError, match="delete it") as info:
        SceneMap.load(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
