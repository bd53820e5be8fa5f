"""Backbone fine-tuning (``backbone.freeze`` partial / none): images go through the model in
training, validation, eval, localize and export, and resume stays exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import assert_localize_matches_eval, tiny_overrides

from transcamp.config import load_config
from transcamp.data import image_source
from transcamp.errors import TransCampError
from transcamp.localizer import Localizer
from transcamp.model import build_backbone, build_model
from transcamp.predict import predict_frames
from transcamp.preprocess import FrameImages
from transcamp.runs import load_run
from transcamp.training.loader import loader_workers
from transcamp.training.loop import train
from transcamp.training.optim import build_optimizer, build_scheduler, param_groups

STEPS = 4


def _cfg(root, cache, mode, *extra):
    return load_config("synth", tiny_overrides(root, cache, f"backbone.freeze={mode}", "backbone.augment_copies=2",
                                                 "optim.name=adam", "optim.lr_start=1e-3", "train.seed=5", *extra,
                                                 steps=STEPS))


@pytest.fixture(scope="module")
def runs(synth_scene, tmp_path_factory):
    """One uninterrupted fine-tuning run per freeze mode, and a partial one cut in two and resumed."""
    cache = synth_scene.parent / "finetune-cache"
    out = tmp_path_factory.mktemp("finetune")
    result = {mode: train(_cfg(synth_scene, cache, mode), out / mode, progress=False) for mode in ("partial", "none")}
    cut = out / "cut"
    train(_cfg(synth_scene, cache, "partial"), cut, max_steps=2, progress=False)
    resumed = train(load_config(cut / "config.yaml"), cut, resume=True, progress=False)
    return synth_scene, cache, result, resumed


def _changed(model, prefix: str) -> bool:
    """Whether the backbone parameters under ``prefix`` moved away from the ImageNet weights."""
    ref = dict(build_backbone("efficientnet_lite0", "imagenet", "all").named_parameters())
    own = {n[len("backbone."):]: p for n, p in model.named_parameters() if n.startswith("backbone.")}
    names = [n for n in own if n.startswith(prefix)]
    assert names, prefix
    return any(not torch.equal(own[n].detach(), ref[n]) for n in names)


def test_loader_workers_build_the_same_batches(runs, tmp_path):
    """Batches built ahead in a DataLoader worker train exactly the weights built in-process do."""
    synth_scene, cache, result, _ = runs
    assert loader_workers(load_config("synth", ["data.root=x"]), fine_tuned=False) == 0
    cfg = _cfg(synth_scene, cache, "partial")
    if loader_workers(cfg, fine_tuned=True) == 1:  # the module's run already used one worker
        ahead = result["partial"]
    else:
        ahead = train(_cfg(synth_scene, cache, "partial", "train.loader_workers=1"), tmp_path / "w1", progress=False)
    here = train(_cfg(synth_scene, cache, "partial", "train.loader_workers=0"), tmp_path / "w0", progress=False)
    ref = here.model.state_dict()
    for key, value in ahead.model.state_dict().items():
        assert torch.equal(value, ref[key]), key


def test_partial_trains_only_the_last_stage(runs):
    model = runs[2]["partial"].model
    assert _changed(model, "body._blocks.15.") and _changed(model, "body._conv_head.")
    assert not _changed(model, "body._blocks.0.") and not _changed(model, "body._conv_stem.")


def test_batchnorm_keeps_imagenet_statistics_unless_asked(runs, synth_scene, tmp_path):
    ref = dict(build_backbone("efficientnet_lite0", "imagenet", "all").named_buffers())
    own = dict(runs[2]["none"].model.backbone.named_buffers())
    assert torch.equal(own["body._bn1.running_mean"], ref["body._bn1.running_mean"])
    res = train(_cfg(synth_scene, runs[1], "partial", "backbone.train_bn=true", "train.steps=1"), tmp_path / "bn",
                  progress=False)
    moved = dict(res.model.backbone.named_buffers())
    assert not torch.equal(moved["body._bn1.running_mean"], ref["body._bn1.running_mean"])
    assert torch.equal(moved["body._bn0.running_mean"], ref["body._bn0.running_mean"])  # a frozen stage


def test_none_trains_the_whole_backbone_but_not_the_classifier(runs):
    model = runs[2]["none"].model
    assert _changed(model, "body._conv_stem.") and _changed(model, "body._blocks.0.")
    assert not _changed(model, "body._fc.")


def test_resume_of_a_fine_tuned_run_is_exact(runs):
    full, resumed = runs[2]["partial"], runs[3]
    assert resumed.step == full.step == STEPS
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys() and any(k.startswith("backbone.") for k in a)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_reloaded_run_predicts_from_images_like_the_trained_model(runs):
    root, cache, result, _ = runs
    res = result["none"]
    run = load_run(res.run_dir)
    assert run.model.backbone is not None and isinstance(run.image_source(), FrameImages)
    from transcamp.datasets import load_dataset

    frames = load_dataset("7scenes", root).split("test")[:8]
    pred = Localizer(run, cache_dir=cache).predict(frames)
    q, t = pred.q, pred.t
    emb = run.embeddings(frames, cache_dir=cache, progress=False)
    graph = run.graph_cache(frames, cache_dir=cache, progress=False)
    q2, t2, _ = predict_frames(res.model.eval(), frames, graph, emb, run.normalizer, run.window_size,
                               images=image_source(run.config))
    assert np.allclose(q, q2, atol=1e-5) and np.allclose(t, t2, atol=1e-5)
    with pytest.raises(TransCampError, match="needs the frames' images"):
        predict_frames(run.model, frames, graph, emb, run.normalizer, run.window_size)


def test_images_through_the_model_match_the_cached_features(synth_scene):
    """Same preprocessing in both modes: before any training the model's own backbone gives the
    cached features, so a frozen and a fine-tuned run start from the same inputs."""
    from transcamp.datasets import load_dataset
    from transcamp.embeddings import compute_embeddings

    frames = load_dataset("7scenes", synth_scene).split("train")[:3]
    cached = compute_embeddings(frames, synth_scene.parent / "finetune-cache", short_side=128, progress=False)
    model = build_model("posenet", backbone="efficientnet_lite0", freeze="none", hidden_dim=16, heads=2).eval()
    images = FrameImages("efficientnet_lite0", 128)(frames).unsqueeze(0)
    with torch.no_grad():
        feats, _ = model.image_features(images, torch.ones(1, 3, dtype=torch.bool))
    assert torch.allclose(feats[0], cached, atol=1e-4)


def test_augmented_images_are_the_cached_copies(synth_scene):
    from transcamp.datasets import load_dataset
    from transcamp.preprocess import augmented_copy, load_image

    frames = load_dataset("7scenes", synth_scene).split("train")[:2]
    loader = FrameImages("efficientnet_lite0", 64, seed=3)
    plain, aug = loader(frames), loader(frames, copies=[1, 2])
    assert plain.shape == aug.shape and plain.shape[:2] == (2, 3)
    assert not torch.equal(plain, aug)
    expect = loader.normalize(augmented_copy(load_image(frames[1].image, 64), frames[1].name, 2, 3))
    assert torch.equal(aug[1], expect)
    assert torch.equal(loader(frames, copies=[1, 2]), aug)  # deterministic


def test_padded_images_never_reach_the_backbone_or_real_nodes():
    torch.manual_seed(0)
    with pytest.warns(UserWarning, match="RANDOM"):
        model = build_model("transcamp", backbone="efficientnet_lite0", backbone_weights="random", freeze="none",
                            hidden_dim=16, heads=2, mpnn_layers=1, graph_layers=1, temporal_layers=1).eval()
    B, N = 2, 3
    node_mask = torch.tensor([[True, True, True], [True, True, False]])
    pair = node_mask.unsqueeze(2) & node_mask.unsqueeze(1)
    batch = {"images": torch.randn(B, N, 3, 32, 40), "node_mask": node_mask, "adj": pair.float(),
             "edge_mask": pair, "rel_init": torch.zeros(B, N, N, 7).index_fill_(-1, torch.tensor([0]), 1.0),
             "order": torch.arange(N).expand(B, N)}
    other = dict(batch, images=batch["images"].clone())
    other["images"][1, 2] = 1e6
    a, b = model(batch), model(other)
    assert torch.allclose(a["q"][node_mask], b["q"][node_mask]) and torch.allclose(a["t"][node_mask], b["t"][node_mask])
    model.train()
    out = model(batch)
    (out["q"][node_mask].sum() + out["t"][node_mask].sum()).backward()
    assert model.backbone.body._conv_stem.weight.grad.abs().sum() > 0


def test_backbone_learning_rate_scale(runs):
    root, cache, _, _ = runs
    model = build_model("posenet", backbone="efficientnet_lite0", freeze="partial", hidden_dim=16, heads=2)
    groups = param_groups(model, 0.1)
    assert len(groups) == 2 and all(p.requires_grad for g in groups for p in g["params"])
    opt = build_optimizer(groups, {"name": "sgd", "lr_start": 1e-3, "weight_decay": 0.0, "momentum": 0.9,
                                     "nesterov": False})
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([1e-3, 1e-4])
    sched = build_scheduler(opt, load_config("synth", [f"data.root={root}", "train.steps=3"]))
    opt.step()
    sched.step()
    sched.step()
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([1e-5, 1e-6])


def test_export_of_a_fine_tuned_run_needs_and_uses_its_backbone(runs, tmp_path):
    from transcamp.export import build_exportable, export_run

    res = runs[2]["partial"]
    with pytest.raises(TransCampError, match="--with-backbone"):
        export_run(res.run_dir, "torchscript", tmp_path / "net.pt")
    run = load_run(res.run_dir)
    net = build_exportable(run, with_backbone=True)
    assert net.backbone is run.model.backbone and run.model.backbone is not None  # the run keeps its own
    meta = export_run(res.run_dir, "torchscript", tmp_path / "net.pt", with_backbone=True, image_size=(96, 64))
    assert meta["max_abs_diff"] < 1e-4


@pytest.mark.parametrize("override, words", [
    ("backbone.freeze=some", "backbone.freeze"),
    ("backbone.lr_scale=0", "backbone.lr_scale"),
    ("backbone.train_bn=3", "backbone.train_bn"),
])
def test_bad_fine_tuning_settings(override, words):
    with pytest.raises(TransCampError, match=words):
        load_config("synth", ["data.root=/x", override])


def test_cpu_mixed_precision_trains_and_float16_is_refused(synth_scene, tmp_path):
    cache = synth_scene.parent / "finetune-cache"
    res = train(load_config("synth", tiny_overrides(synth_scene, cache, "train.amp=true", "train.amp_cpu=true",
                                                    steps=2)), tmp_path / "amp", progress=False)
    assert res.step == 2 and all(torch.isfinite(p).all() for p in res.model.parameters())
    with pytest.raises(TransCampError, match="bfloat16"):
        train(load_config("synth", tiny_overrides(synth_scene, cache, "train.amp=true", "train.amp_cpu=true",
                                                      "train.amp_dtype=float16", steps=1)),
                tmp_path / "fp16", progress=False)


def test_amp_on_the_cpu_needs_amp_cpu(synth_scene, tmp_path, capsys):
    """``train.amp`` alone autocasts on CUDA only: on the CPU, bf16 autocast was measured up to 10x slower."""
    cache = synth_scene.parent / "finetune-cache"
    res = train(load_config("synth", tiny_overrides(synth_scene, cache, "train.amp=true", steps=1)),
                tmp_path / "amp", progress=True)
    assert res.step == 1 and "train.amp applies on CUDA only" in capsys.readouterr().err


def test_tensorboard_events_are_written(synth_scene, tmp_path):
    pytest.importorskip("tensorboard")
    cache = synth_scene.parent / "finetune-cache"
    train(load_config("synth", tiny_overrides(synth_scene, cache, steps=2)), tmp_path / "tb", progress=False)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tb" / "tensorboard"))
    acc.Reload()
    assert "loss" in acc.Tags()["scalars"]
    assert [e.step for e in acc.Scalars("loss")] == [1, 2]


def test_eval_and_localize_of_a_fine_tuned_run_agree(runs, tmp_path):
    """`transcamp eval` and `transcamp localize` both feed the fine-tuned backbone images (with
    the same windows and graphs they give the same poses)."""
    root, _, result, _ = runs
    assert_localize_matches_eval(result["partial"].run_dir, root, tmp_path)
