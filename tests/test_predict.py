"""The prediction path (predict_frames, load_run) and the embedding cache."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import copy_test_images, tiny_overrides, tiny_run

from transcamp.config import cache_root, load_config
from transcamp.data import load_parts
from transcamp.embeddings import FeatureStore, cache_key, compute_embeddings, frame_keys
from transcamp.errors import TransCampError
from transcamp.localize import localize
from transcamp.localizer import Localizer
from transcamp.model.build import build_network, model_config
from transcamp.predict import predict_frames
from transcamp.runs import Run, load_run
from transcamp.training.loop import train
from transcamp.training.state import seed_everything


@pytest.fixture(scope="module")
def part(synth_scene):
    cfg = load_config("synth", tiny_overrides(synth_scene, synth_scene.parent / "train-cache"))
    return cfg, load_parts(cfg, cache_root(cfg), "cpu", progress=False)[0]


class ConstantModel(torch.nn.Module):
    """Identity rotation and zero (normalised) translation for every node."""

    def forward(self, batch):
        B, N = batch["node_mask"].shape
        q = torch.zeros(B, N, 4)
        q[..., 0] = 1
        return {"q": q, "t": torch.zeros(B, N, 3), "attention": batch["adj"]}


class FakeEncoder:
    """Mean colour of the image as a 3-d feature (no network), counting its calls."""

    def __init__(self):
        self.images = 0

    def encode_arrays(self, images):
        self.images += len(images)
        return np.stack([np.asarray(img, dtype=np.float32).mean((0, 1)) for img in images])


def test_predict_frames_every_frame_once_in_world_units(part):
    cfg, p = part
    q, t, extras = predict_frames(ConstantModel(), p.test, p.graph, p.test_feats, p.normalizer, window_size=4)
    M = len(p.test)
    assert q.shape == (M, 4) and t.shape == (M, 3) and q.dtype == np.float64
    assert np.allclose(t, p.normalizer.mean) and np.allclose(q, [1, 0, 0, 0])
    covered = sorted(i for w in extras["windows"] for i in w)
    assert covered == list(range(M))
    assert extras["no_edge"].shape == (M,) and len(extras["attention"]) == len(extras["windows"])
    for w, att in zip(extras["windows"], extras["attention"]):
        assert att.shape == (len(w), len(w))
    _, _, no_graph = predict_frames(ConstantModel(), p.test, None, p.test_feats, p.normalizer, window_size=4)
    assert no_graph["no_edge"].all()


def test_predict_frames_unit_quaternions_and_errors(part):
    cfg, p = part
    seed_everything(0)
    model = build_network("transcamp", model_config(cfg), p.test_feats.shape[-1])
    q, t, extras = predict_frames(model, p.test, p.graph, p.test_feats, p.normalizer, window_size=4, skip=2)
    assert np.allclose(np.linalg.norm(q, axis=1), 1) and (q[:, 0] >= 0).all() and np.isfinite(t).all()
    assert all(np.all(np.diff(w) == 2) for w in extras["windows"] if len(w) > 1)
    with pytest.raises(TransCampError, match="embeddings for"):
        predict_frames(model, p.test, p.graph, p.test_feats[:3], p.normalizer, window_size=4)


def test_load_run_round_trip(synth_scene, tmp_path):
    cfg = load_config("synth", tiny_overrides(synth_scene, synth_scene.parent / "train-cache"))
    result = train(cfg, tmp_path / "run", progress=False)
    run = load_run(tmp_path / "run")
    assert isinstance(run, Run)
    assert run.variant == "transcamp" and run.step == 6 and run.window_size == 4 and run.skip == 1
    assert run.config["model"]["hidden_dim"] == 16 and run.feature_dim == result.model.cfg.input_dim
    for k, v in result.model.state_dict().items():
        assert torch.equal(v, run.model.state_dict()[k])
    p = load_parts(cfg, cache_root(cfg), "cpu", progress=False)[0]
    pred = Localizer(run).predict(p.test)
    q, t = pred.q, pred.t
    from transcamp.metrics import pose_errors

    te, re = pose_errors(q, t, np.stack([f.q for f in p.test]), np.stack([f.t for f in p.test]))
    assert np.median(te) == pytest.approx(result.metrics["test_median_translation_error"])
    assert np.median(re) == pytest.approx(result.metrics["test_median_rotation_error_deg"])
    with pytest.raises(TransCampError, match="checkpoint.pt is missing"):
        (tmp_path / "run" / "checkpoint.pt").unlink()
        load_run(tmp_path / "run")


def test_retrieval_run_returns_training_poses(synth_scene, tmp_path):
    cfg = load_config("synth", tiny_overrides(synth_scene, synth_scene.parent / "train-cache",
                                                "model.variant=retrieval"))
    train(cfg, tmp_path / "ret", progress=False)
    run = load_run(tmp_path / "ret")
    p = load_parts(cfg, cache_root(cfg), "cpu", progress=False, need_graph=False)[0]
    pred = Localizer(run).predict(p.train)
    t, extras = pred.t, pred.extras
    assert np.allclose(t, np.stack([f.t for f in p.train]), atol=1e-5)
    assert (extras["retrieved"] == np.arange(len(p.train))).all()


def test_embedding_cache_is_reused_and_resumable(synth_scene, tmp_path, capsys):
    from transcamp.datasets import load_dataset

    frames = load_dataset("7scenes", synth_scene).split("test")[:10]
    enc = FakeEncoder()
    first = compute_embeddings(frames, tmp_path, "fake", "w", 64, batch_size=4, encoder=enc, progress=False)
    assert first.shape == (10, 3) and enc.images == 10
    again = compute_embeddings(frames, tmp_path, "fake", "w", 64, batch_size=4, encoder=enc, progress=False)
    assert torch.equal(first, again) and enc.images == 10
    folder = tmp_path / "embeddings" / cache_key("fake", "w", 64)
    shards = sorted(folder.glob("shard-*.npz"))
    assert len(shards) == 3
    shards[1].write_bytes(b"cut short by a kill")
    assert len(FeatureStore(folder).missing(frame_keys(frames))) == 4
    assert not shards[1].exists() and f"{shards[1]}: damaged cache file" in capsys.readouterr().err
    resumed = compute_embeddings(frames, tmp_path, "fake", "w", 64, batch_size=4, encoder=enc, progress=False)
    assert torch.equal(first, resumed) and enc.images == 14
    other_size = compute_embeddings(frames, tmp_path, "fake", "w", 32, encoder=enc, progress=False)
    assert enc.images == 24 and other_size.shape == first.shape


def test_embeddings_follow_the_image_bytes(synth_scene, tmp_path):
    """An image replaced under the same name is encoded again (its new features, not the old ones);
    the unchanged images are read back, and a shard folder and file are private (0700, 0600)."""
    import shutil

    from transcamp.datasets import load_dataset

    frames = load_dataset("7scenes", synth_scene).split("test")[:4]
    moved = []
    for f in frames:
        shutil.copy(f.image, tmp_path / Path(f.image).name)
        moved.append(dataclasses.replace(f, image=tmp_path / Path(f.image).name))
    enc = FakeEncoder()
    first = compute_embeddings(moved, tmp_path / "c", "fake", "w", 64, encoder=enc, progress=False)
    shutil.copy(frames[3].image, moved[0].image)
    again = compute_embeddings(moved, tmp_path / "c", "fake", "w", 64, encoder=enc, progress=False)
    assert enc.images == 5 and torch.equal(again[1:], first[1:]) and torch.equal(again[0], first[3])
    assert torch.equal(again, compute_embeddings(moved, tmp_path / "fresh", "fake", "w", 64, encoder=FakeEncoder(),
                                                 progress=False))
    folder = tmp_path / "c" / "embeddings" / cache_key("fake", "w", 64)
    assert oct(folder.stat().st_mode & 0o777) == "0o700"
    assert {oct(p.stat().st_mode & 0o777) for p in folder.iterdir()} == {"0o600"}


def test_localize_with_a_cache_follows_replaced_images(tmp_path_factory, synth_scene, tmp_path):
    """`transcamp localize --cache C` on a folder whose images were replaced (the same names, other
    pictures) gives the new images' poses, those an empty cache gives, not the old images'; run
    again on the unchanged folder, it reuses the cache and writes no new file there."""
    run_dir = tiny_run(tmp_path_factory, synth_scene)
    (tmp_path / "q").mkdir()
    folder = copy_test_images(tmp_path / "q", synth_scene, 6)

    def poses(label, cache):
        r = localize(run_dir, folder, tmp_path / f"{label}.txt", sequential=True, window=3, device="cpu",
                     intrinsics=synth_scene / "intrinsics.txt", progress=False, cache_dir=cache)
        return np.concatenate([r.q, r.t], 1)

    old = poses("old", tmp_path / "C")
    images = sorted(folder.iterdir())
    for path, data in zip(images, [p.read_bytes() for p in reversed(images)]):
        path.write_bytes(data)
    new = poses("new", tmp_path / "C")
    np.testing.assert_allclose(new, poses("fresh", tmp_path / "D"), atol=1e-6)
    assert not np.allclose(new, old, atol=1e-3)
    files = {p: p.stat().st_mtime_ns for p in (tmp_path / "C").rglob("*.np[yz]")}
    np.testing.assert_allclose(poses("again", tmp_path / "C"), new, atol=1e-6)
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "C").rglob("*.np[yz]")} == files


def test_augmented_copies(synth_scene, tmp_path):
    from transcamp.datasets import load_dataset

    frames = load_dataset("7scenes", synth_scene).split("test")[:4]
    feats = compute_embeddings(frames, tmp_path, "fake", "w", 64, copies=2, seed=1, encoder=FakeEncoder(),
                               progress=False)
    assert feats.shape == (3, 4, 3)
    assert not torch.equal(feats[0], feats[1]) and not torch.equal(feats[1], feats[2])
    again = compute_embeddings(frames, tmp_path / "b", "fake", "w", 64, copies=2, seed=1, encoder=FakeEncoder(),
                               progress=False)
    assert torch.equal(feats, again)


def test_unordered_windows_anchor_each_frame(part):
    cfg, p = part
    q, t, extras = predict_frames(ConstantModel(), p.test, p.graph, p.test_feats, p.normalizer, window_size=4,
                                  unordered=True)
    assert len(extras["windows"]) == len(p.test)
    assert [w[0] for w in extras["windows"]] == list(range(len(p.test)))
    assert all(len(w) == 4 for w in extras["windows"]) and np.isfinite(t).all()
