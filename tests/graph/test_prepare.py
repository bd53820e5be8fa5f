"""The feature/match cache: exact round trip, resume after interruption, invalidation, CLI."""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from transcamp.config_keys import DEFAULTS
from transcamp.errors import TransCampError
from transcamp.graph import prepare as prep
from transcamp.graph import workers
from transcamp.graph.cache import GraphCache, GraphSettings, select_pairs, two_view_errors
from transcamp.graph.features import extract_file
from transcamp.graph.prepare import prepare_frames
from transcamp.graph.viewgraph import graph_from_keypoints
from transcamp.io import write_atomic_npz

SETTINGS = GraphSettings(long_side=320, max_keypoints=384, two_view=True, corr_per_edge=8)


@dataclass
class Frame:
    name: str
    image: Path
    sequence: str
    index: int
    K: np.ndarray | None = None
    split: str = "train"


@pytest.fixture(scope="module")
def frames(shared_data):
    root = shared_data / "kitti_seq1"
    K = np.array((root / "calib.txt").read_text().split("\n")[0].split()[:12], float).reshape(3, 4)[:, :3]
    return [Frame(f"image_l/{i:06d}.png", root / "image_l" / f"{i:06d}.png", "00", i, K) for i in range(8)]


@pytest.fixture(scope="module")
def prepared(frames, tmp_path_factory):
    d = tmp_path_factory.mktemp("cache")
    return prepare_frames(frames, d, SETTINGS, pairs="temporal", k=2, progress=False), d


def test_graph_from_cache_equals_direct_computation(prepared, frames):
    cache, d = prepared
    names = [f.name for f in frames[2:5]]
    kps = [extract_file(f.image, "sift", 384, 320) for f in frames[2:5]]
    direct = graph_from_keypoints(
        kps, kc=8, names=names, K_i=frames[0].K, K_j=frames[0].K, two_view=True, ratio=0.8, min_inliers=15
    )
    assert direct.num_edges == 3
    assert cache.graph(names).equals(direct)
    assert GraphCache(d, frames=frames).graph(names).equals(direct)  # settings read back from current.json


def test_kept_matches_are_those_on_disk_and_not_read_back(frames, tmp_path):
    """keep=True answers from memory what it computed: the same graph as the files give."""
    names = [f.name for f in frames[:4]]
    kept = prepare_frames(frames[:4], tmp_path, SETTINGS, pairs="temporal", k=2, progress=False, keep=True)
    from_disk = GraphCache(tmp_path, frames=frames[:4]).graph(names)
    for f in kept.match_dir.glob("*.npz"):
        f.unlink()
    assert kept.graph(names).equals(from_disk)
    assert GraphCache(tmp_path, frames=frames[:4]).graph(names).num_edges == 0   # (the files are gone: not read back)
    a, b = names[0], names[1]
    m, back = kept.match(a, b), kept.match(b, a)
    assert np.array_equal(back.idx, m.idx[:, ::-1]) and np.allclose(back.rel_init, m.rel_inverse)


def test_unpersisted_matches_live_in_memory_only(frames, tmp_path):
    """persist=False (localize's temporary cache): no match file is written, the cache answers
    from memory as a written one does (both directions), and a second prepare computes nothing."""
    names = [f.name for f in frames[:4]]
    on_disk = prepare_frames(frames[:4], tmp_path / "disk", SETTINGS, pairs="temporal", k=2, progress=False)
    held = prepare_frames(frames[:4], tmp_path / "mem", SETTINGS, pairs="temporal", k=2, progress=False,
                          keep=True, persist=False)
    assert list(held.match_dir.glob("*.npz")) == [] and any(held.feature_dir.glob("*.npz"))
    assert held.graph(names).equals(on_disk.graph(names))
    assert all(held.has_pair(b, a) for a, b in held.pairs)
    held.prepare(frames[:4], held.pairs, progress=False)
    assert held.last_run["pairs_computed"] == 0
    a, b = names[0], names[1]
    assert np.array_equal(held.match(b, a).idx, on_disk.match(b, a).idx)
    with pytest.raises(ValueError, match="keep_computed"):
        GraphCache(tmp_path / "other", SETTINGS, persist=False)


def test_statistics_are_reused_until_something_is_computed(frames, tmp_path, monkeypatch):
    first = prepare_frames(frames[:5], tmp_path, SETTINGS, pairs="temporal", k=2, progress=False)
    calls = []
    real = GraphCache.stats
    monkeypatch.setattr(GraphCache, "stats", lambda self, *a: calls.append(1) or real(self, *a))
    again = prepare_frames(frames[:5], tmp_path, SETTINGS, pairs="temporal", k=2, progress=False)
    assert calls == [] and again.summary["last_run"]["pairs_reused"] == len(again.pairs)
    assert {k: v for k, v in again.summary.items() if k != "last_run"} == \
        {k: v for k, v in first.summary.items() if k != "last_run"}
    prepare_frames(frames[:4], tmp_path, SETTINGS, pairs="temporal", k=2, progress=False)   # other frames
    next(iter(again.match_dir.glob("*.npz"))).unlink()      # a pair computed again: summarised again
    redone = prepare_frames(frames[:5], tmp_path, SETTINGS, pairs="temporal", k=2, progress=False)
    assert len(calls) == 2 and redone.summary["last_run"]["pairs_computed"] == 1


def test_match_files_and_windows_are_read_once_and_shared_read_only(frames, tmp_path, monkeypatch):
    """A match file is read once per process until it changes; a window is assembled once per cache
    until a pair is computed; what both hand out cannot be written."""
    cache = prepare_frames(frames[:3], tmp_path, SETTINGS, pairs="temporal", k=1, progress=False)
    a, b, c = (f.name for f in frames[:3])
    path = cache.pair_path(a, b)
    first = workers.read_match_file(path)
    assert workers.read_match_file(path) is first and GraphCache(tmp_path, frames=frames[:3]).match(a, b) is first[0]
    with pytest.raises(ValueError, match="read-only"):
        first[0].xy_i[0, 0] = 0
    with np.load(path) as z:
        arrays = dict(z)
    write_atomic_npz(path, **{**arrays, "score": np.float64(0.25)})
    def touch(p):
        os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 10**9))

    touch(path)
    assert workers.read_match_file(path)[0].score == 0.25          # (the file changed: read again)
    monkeypatch.setattr(workers, "MATCH_MEMO_BYTES", 1)
    touch(cache.pair_path(b, c))
    assert workers.read_match_file(cache.pair_path(b, c)) is not None
    assert len(workers._MATCH_MEMO) == 0 and workers._MATCH_MEMO_SIZE[0] == 0

    window = cache.graph([a, b, c])
    assert cache.graph([a, b, c]) is window and window.scores[0, 2] == 0
    with pytest.raises(ValueError, match="read-only"):
        window.scores[0, 1] = 1
    cache.prepare(frames[:3], [(a, c)], progress=False)
    assert cache.graph([a, b, c]) is not window and cache.graph([a, b, c]).num_inliers[0, 2] > 0


def test_pairs_not_computed_are_non_edges_and_order_is_respected(prepared, frames):
    cache, _ = prepared
    g = cache.graph([frames[0].name, frames[5].name])
    assert g.num_edges == 0 and g.scores[0, 0] == 1
    fwd = cache.graph([frames[1].name, frames[2].name])
    rev = cache.graph([frames[2].name, frames[1].name])
    assert fwd.scores[0, 1] == rev.scores[0, 1] > 0
    assert np.array_equal(fwd.corr[0, 1], rev.corr[1, 0])
    assert np.allclose(fwd.rel_init[0, 1], rev.rel_init[1, 0])


def test_stats_written(prepared):
    cache, d = prepared
    st = json.loads((cache.match_dir / "stats.json").read_text())
    assert st["num_frames"] == 8 and st["num_pairs"] == 7 + 6
    assert st["num_edges"] > 0 and 0 < st["m_ij_edges"]["q50"] <= 1
    assert st["edges_per_node"]["q100"] <= 4 and st["seconds_per_image"] > 0 and st["seconds_per_pair"] > 0
    assert "inliers_per_edge" in st and "frames 8" in prep.format_stats(st)
    assert json.loads((d / "current.json").read_text())["settings"] == SETTINGS.to_dict()


def test_interrupted_prepare_resumes_only_missing_work(frames, tmp_path):
    sub = frames[:5]
    seen = []

    def boom(kind, key):
        seen.append(kind)
        if kind == "pair" and seen.count("pair") == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        prepare_frames(sub, tmp_path, SETTINGS, k=2, progress=False, callback=boom)
    cache = GraphCache(tmp_path, SETTINGS, frames=sub)
    done = sorted(cache.match_dir.glob("*.npz"))
    assert len(done) == 3 and not list(tmp_path.rglob("*.tmp-*"))
    stamps = {p: p.stat().st_mtime_ns for p in done}
    redone = []
    again = prepare_frames(
        sub, tmp_path, SETTINGS, k=2, progress=False, callback=lambda k, n: redone.append(k)
    )
    assert again.last_run["features_computed"] == 0 and again.last_run["pairs_computed"] == 7 - 3
    assert redone == ["pair"] * 4
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())
    victim = cache.pair_path(sub[0].name, sub[1].name)
    victim.unlink()
    third = prepare_frames(sub, tmp_path, SETTINGS, k=2, progress=False)
    assert third.last_run["pairs_computed"] == 1 and victim.exists()


def test_files_are_keyed_by_image_content(frames, tmp_path):
    """An image replaced under the same name gets new features and matches (those of its new bytes),
    the others are reused; a cache that knew the old bytes forgets what it held of them."""
    folder = tmp_path / "images"
    folder.mkdir()
    copies = []
    for f in frames[:3]:
        (folder / Path(f.image).name).write_bytes(Path(f.image).read_bytes())
        copies.append(Frame(f.name, folder / Path(f.image).name, f.sequence, f.index, f.K))
    names = [f.name for f in copies]
    first = prepare_frames(copies, tmp_path / "c", SETTINGS, k=2, progress=False)
    before = first.graph(names)
    copies[1].image.write_bytes(Path(frames[6].image).read_bytes())
    again = prepare_frames(copies, tmp_path / "c", SETTINGS, k=2, progress=False)
    assert again.last_run["features_computed"] == 1 and again.last_run["pairs_computed"] == 2
    assert again.last_run["pairs_reused"] == 1
    fresh = prepare_frames(copies, tmp_path / "fresh", SETTINGS, k=2, progress=False)
    assert again.graph(names).equals(fresh.graph(names)) and not again.graph(names).equals(before)
    assert again.summary["num_edges"] == fresh.summary["num_edges"]
    first.add_frames(copies)   # (the first cache learns of the new bytes: its windows are assembled again)
    assert first.graph(names).equals(fresh.graph(names))
    unchanged = prepare_frames(copies, tmp_path / "c", SETTINGS, k=2, progress=False)
    assert unchanged.last_run["features_computed"] == 0 and unchanged.last_run["pairs_computed"] == 0


def test_cache_files_and_folders_are_private(frames, tmp_path):
    """Cache folders 0700 (the cache root too, when prepare creates it) and files 0600."""
    root = tmp_path / "new-root"
    cache = prep.prepare_graph_cache(frames[:3], root, {**DEFAULTS["graph"], **SETTINGS.to_dict(), "neighbours": 1},
                                     progress=False)
    assert oct(root.stat().st_mode & 0o777) == "0o700"
    folders = [p for p in root.rglob("*") if p.is_dir()]
    files = [p for p in root.rglob("*") if p.is_file()]
    assert folders and files
    assert {oct(p.stat().st_mode & 0o777) for p in folders} == {"0o700"}
    assert {oct(p.stat().st_mode & 0o777) for p in files} == {"0o600"}
    assert cache.summary["num_pairs"] == 2


def test_settings_change_invalidates(frames, tmp_path):
    sub = frames[:3]
    a = prepare_frames(sub, tmp_path, SETTINGS, k=1, progress=False)
    same = prepare_frames(sub, tmp_path, GraphSettings(**SETTINGS.to_dict()), k=1, progress=False)
    assert same.last_run["features_computed"] == 0 and same.last_run["pairs_computed"] == 0
    kc_only = GraphSettings(**{**SETTINGS.to_dict(), "corr_per_edge": 4})
    assert GraphCache(tmp_path, kc_only).match_dir == a.match_dir
    matcher = prepare_frames(
        sub, tmp_path, GraphSettings(**{**SETTINGS.to_dict(), "ratio": 0.7}), k=1, progress=False
    )
    assert matcher.feature_dir == a.feature_dir and matcher.match_dir != a.match_dir
    assert matcher.last_run["features_computed"] == 0 and matcher.last_run["pairs_computed"] == 2
    feats = prepare_frames(
        sub, tmp_path, GraphSettings(**{**SETTINGS.to_dict(), "features": "orb"}), k=1, progress=False
    )
    assert feats.feature_dir != a.feature_dir and feats.last_run["features_computed"] == 3


def test_features_are_adopted_from_another_cache_of_the_same_settings(prepared, frames, tmp_path):
    """``adopt_features``: a second cache takes the feature files of the same images under its own
    names, so prepare extracts nothing; other settings, its own folder and files it has are skipped."""
    cache, folder = prepared
    renamed = [Frame(f"@q/{f.name}", f.image, f.sequence, f.index, f.K) for f in frames[:3]]
    target = GraphCache(tmp_path, SETTINGS, frames=renamed)
    names = [(f.name, r.name) for f, r in zip(frames[:3], renamed)] + [("never/prepared.png", "@q/x.png")]
    assert target.adopt_features(folder, names) == 3
    assert target.adopt_features(folder, names) == 0                          # already there
    assert GraphCache(tmp_path / "orb", GraphSettings(**{**SETTINGS.to_dict(), "features": "orb"}),
                      frames=renamed).adopt_features(folder, names) == 0
    assert cache.adopt_features(folder, [(f.name, f.name + "x") for f in frames]) == 0   # its own folder
    again = prepare_frames(renamed, tmp_path, SETTINGS, k=1, progress=False)
    assert again.last_run["features_computed"] == 0 and again.last_run["features_reused"] == 3
    np.testing.assert_array_equal(again.keypoints(renamed[1].name).desc, cache.keypoints(frames[1].name).desc)


def test_select_pairs_caps_and_modes():
    fs = [Frame(f"{s}/{i}", Path("x"), s, i) for s in ("a", "b") for i in range(6)]
    t = select_pairs(fs, "temporal", k=2)
    assert len(t) == 2 * (5 + 4)
    assert all(a.split("/")[0] == b.split("/")[0] for a, b in t)
    assert ("a/0", "a/2") in t and ("a/0", "a/3") not in t
    assert len(select_pairs(fs, "all")) == 12 * 11 // 2
    desc = np.eye(12, dtype=np.float32)
    desc[0, 7] = desc[7, 0] = 0.9
    r = select_pairs(fs, "retrieval", k=1, descriptors=desc)
    assert ("a/0", "b/1") in r
    tr = select_pairs(fs, "temporal", k=1, r=1, descriptors=desc)
    assert set(select_pairs(fs, "temporal", k=1)) < set(tr) and ("a/0", "b/1") in tr
    strided = select_pairs(fs, "temporal", k=4, stride=2)   # windows of 3 taking every 2nd frame
    assert set(strided) == {(f"{q}/{i}", f"{q}/{j}") for q in "ab" for i in range(6) for j in (i + 2, i + 4) if j < 6}
    assert set(strided) < set(select_pairs(fs, "temporal", k=4))
    assert prep.pair_stride({"window": 3, "skip": 2}) == 2
    assert prep.pair_stride({"window": 3, "skip": 2, "neighbours": 4}) == 1
    assert prep.pair_stride({"window": 3, "skip": 2, "unordered": True}) == 1
    with pytest.raises(TransCampError, match="stride"):
        select_pairs(fs, "temporal", stride=0)
    with pytest.raises(TransCampError):
        select_pairs(fs, "nearest")
    with pytest.raises(TransCampError):
        select_pairs(fs, "retrieval", k=1)


def test_errors_name_the_problem(tmp_path, frames):
    with pytest.raises(TransCampError, match="current.json"):
        GraphCache(tmp_path / "empty")
    with pytest.raises(TransCampError, match="nope"):
        GraphCache(tmp_path, SETTINGS).graph(["nope"])
    with pytest.raises(TransCampError, match="features"):
        GraphSettings(features="surf")
    with pytest.raises(TransCampError):
        prepare_frames([], tmp_path, SETTINGS)


def test_cli_prepare_prints_statistics(frames, tmp_path, monkeypatch, capsys):
    class FakeDataset:
        def __init__(self):
            self.frames = frames[:4]

        def split(self, name):
            return [f for f in self.frames if f.split == name]

    calls = {}

    def load_dataset(fmt, root, scene=None, split_every=None, skip_unreadable=False):
        calls.update(fmt=fmt, root=root, scene=scene, split_every=split_every)
        return FakeDataset()

    monkeypatch.setattr(prep, "load_dataset", load_dataset)
    parser = argparse.ArgumentParser()
    prep.configure_parser(parser)
    args = parser.parse_args(
        [
            "--format",
            "kitti",
            "--root",
            "R",
            "--cache",
            str(tmp_path),
            "--split-every",
            "5",
            "--long-side",
            "320",
            "--max-keypoints",
            "256",
            "--neighbours",
            "1",
            "--quiet",
        ]
    )
    assert prep.run(args) == 0
    out = capsys.readouterr().out
    assert "edges per node" in out and "m_ij on edges" in out and "per pair" in out
    assert calls == {"fmt": "kitti", "root": Path("R"), "scene": None, "split_every": 5}
    folder = prep.graph_cache_dir(frames[:4], tmp_path)  # the layout training uses
    assert GraphCache(folder, frames=frames[:2]).graph([f.name for f in frames[:2]]).num_edges == 1
    assert GraphCache(folder).settings == prep.graph_settings(prep.config_from_args(args)["graph"])


def test_two_view_errors_against_known_poses():
    from transcamp.poses import axis_angle_to_quat

    @dataclass
    class Posed:
        q: np.ndarray
        t: np.ndarray

    from transcamp.poses import quat_multiply

    def turn(axis, deg):
        return np.asarray(axis_angle_to_quat(torch.tensor(axis, dtype=torch.float64), torch.tensor(np.radians(deg))))

    qa = turn([0.0, 1.0, 0.0], 17.0)
    # b: 2 units ahead along a's optical axis, turned 10 degrees about a's y axis: T_ab = (turn(y, 10), (0, 0, 2))
    a = Posed(qa, np.array([1.0, 2.0, 3.0]))
    b = Posed(np.asarray(quat_multiply(qa, turn([0, 1, 0], 10.0))), a.t + 2.0 * _rotate(qa, [0, 0, 1.0]))
    exact = np.concatenate([turn([0, 1, 0], 10.0), [0, 0, 1.0]])
    assert np.allclose(two_view_errors(exact, a, b), (0.0, 0.0), atol=1e-6)
    inverted = np.concatenate([turn([0, 1, 0], -10.0), [0, 0, -1.0]])  # T_ba instead of T_ab
    assert np.allclose(two_view_errors(inverted, a, b), (20.0, 180.0), atol=1e-5)
    tilted = np.concatenate([quat_multiply(turn([0, 1, 0], 10.0), turn([1, 0, 0], 2.0)),
                             [0.0, np.sin(np.radians(5.0)), np.cos(np.radians(5.0))]])
    assert np.allclose(two_view_errors(tilted, a, b), (2.0, 5.0), atol=1e-5)
    assert two_view_errors(exact, a, Posed(None, None)) is None


def _rotate(q, v):
    from transcamp.poses import quat_to_matrix

    return np.asarray(quat_to_matrix(torch.tensor(q))) @ np.asarray(v)


def test_stats_compare_two_view_poses_with_the_dataset(shared_data, tmp_path):
    """On real KITTI frames the essential-matrix rotations agree with the GPS/INS poses to a
    fraction of a degree (and the statistics say so)."""
    from transcamp.datasets import load_dataset

    frames = load_dataset("kitti", shared_data / "kitti_seq1").frames[:6]
    cache = prepare_frames(frames, tmp_path, SETTINGS, pairs="temporal", k=1, progress=False)
    tv = cache.summary["two_view_vs_ground_truth"]
    assert tv["edges"] == 5
    assert tv["rotation_error_deg"]["q50"] < 0.5 and tv["direction_error_deg"]["q50"] < 5
    assert "two-view pose vs ground truth, 5 edges" in prep.format_stats(cache.summary)


def test_matching_speed_script_times_every_stage(synth_scene, tmp_path, capsys):
    """``scripts/matching_speed.py`` (CHANGELOG.md, "Faster matching") on a small prepared cache."""
    import runpy

    from transcamp.datasets import load_dataset

    train = load_dataset("7scenes", synth_scene).split("train")[:12]
    cache = prepare_frames(train, tmp_path / "graph", SETTINGS, pairs="temporal", k=3, progress=False)
    script = Path(__file__).resolve().parents[2] / "scripts" / "matching_speed.py"
    main = runpy.run_path(str(script), run_name="matching_speed")["main"]
    main([str(cache.root), "--intrinsics", str(synth_scene / "intrinsics.txt"), "--pairs", "6"])
    out = capsys.readouterr().out.splitlines()
    times = {line.split()[0]: line.split()[1] for line in out[:-1]}
    assert set(times) == {"sift_per_image", "nearest_neighbours", "cv2_bfmatcher", "pose_from_essential",
                          "cv2_recover_pose", "match_pair", "read_match_file"}
    assert all(float(v) > 0 for v in times.values())
    assert out[-1].startswith("pose_from_essential chose recoverPose's pose on")
    with pytest.raises(SystemExit, match="at least 8 feature files"):
        few = prepare_frames(train[:3], tmp_path / "few", SETTINGS, pairs="temporal", k=1, progress=False)
        main([str(few.root), "--intrinsics", str(synth_scene / "intrinsics.txt")])
