"""`transcamp train`: configs and overrides, exact resume, non-finite loss, --init-from, learning."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers import tiny_overrides

from transcamp.config import CONFIG_DIR, cache_root, load_config
from transcamp.data import load_parts
from transcamp.errors import TransCampError
from transcamp.model.build import build_network, model_config
from transcamp.training.loop import train
from transcamp.training.optim import build_optimizer, geometric_lr_factor, param_groups
from transcamp.training.state import seed_everything


@pytest.fixture(scope="module")
def scene(synth_scene) -> tuple[Path, Path]:
    """(scene root, cache folder shared by every test session run on this scene)."""
    return synth_scene, synth_scene.parent / "train-cache"


def state_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------- configs


def test_packaged_configs_load_and_validate():
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    assert names == ["7scenes", "cambridge", "fox", "kitti", "robotcar", "synth"]
    for name in names:
        cfg = load_config(name, ["data.root=/somewhere"])
        assert cfg["model"]["variant"] == "transcamp"
        model_config(cfg)
    paper = load_config("7scenes", ["data.root=/x"])
    assert paper["optim"]["name"] == "sgd"
    assert (paper["optim"]["lr_start"], paper["optim"]["lr_end"]) == (1e-3, 1e-5)


def test_set_overrides_types_and_nesting(tmp_path):
    cfg = load_config("synth", ["train.steps=12", "optim.lr_start=2e-3", "model.hidden_dim=32",
                                  "data.root=/data/x", "train.amp=true", "graph.neighbours=null"])
    assert cfg["train"]["steps"] == 12 and cfg["optim"]["lr_start"] == 2e-3
    assert cfg["model"]["hidden_dim"] == 32 and cfg["data"]["root"] == "/data/x"
    assert cfg["train"]["amp"] is True and cfg["graph"]["neighbours"] is None
    several = tmp_path / "several.yaml"
    several.write_text(yaml.safe_dump({"data": [{"format": "7scenes", "root": "/a"},
                                                {"format": "scannet", "root": "/b", "scene": "s0"}]}))
    cfg = load_config(several, ["data.1.scene=s1"])
    assert [d["root"] for d in cfg["data"]] == ["/a", "/b"] and cfg["data"][1]["scene"] == "s1"
    assert cfg["data"][0]["split_every"] is None


@pytest.mark.parametrize("override, words", [
    ("train.stepz=3", ["train.stepz", "unknown"]),
    ("nosection.x=1", ["nosection", "unknown"]),
    ("train.steps=-4", ["train.steps", "positive"]),
    ("train.steps", ["KEY=VALUE"]),
    ("model.variant=bogus", ["model.variant", "bogus"]),
    ("optim.name=rmsprop", ["optim.name", "rmsprop"]),
    ("train.steps.x=1", ["train.steps", "not a section"]),
])
def test_bad_overrides_are_clear_errors(override, words):
    with pytest.raises(TransCampError) as err:
        load_config("synth", ["data.root=/x", override])
    for word in words:
        assert word in str(err.value)


def test_bad_config_file_keys(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("data:\n  format: 7scenes\n  root: /x\ntrain:\n  stepss: 3\n")
    with pytest.raises(TransCampError, match=r"bad\.yaml.*stepss"):
        load_config(path)
    path.write_text("data: [1, 2\n")
    with pytest.raises(TransCampError, match="invalid YAML"):
        load_config(path)
    with pytest.raises(TransCampError, match="no such file"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(TransCampError, match="data.*root"):
        load_config("synth", ["data.root=null"])
    with pytest.raises(TransCampError, match="backbone section"):
        model_config(load_config("synth", ["data.root=/x", "model.backbone=resnet18"]))


def test_geometric_schedule():
    lrs = [geometric_lr_factor(s, 5, 1e-3, 1e-5) * 1e-3 for s in range(5)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-5)
    ratios = np.array(lrs[1:]) / np.array(lrs[:-1])
    assert np.allclose(ratios, ratios[0])


# --------------------------------------------------------------------------- runs


@pytest.mark.parametrize("ema", [None, 0.9])
def test_resume_is_exact(scene, tmp_path, ema):
    root, cache = scene
    ema_set = f"train.ema={ema or 'null'}"
    cfg = load_config("synth", tiny_overrides(root, cache, "train.steps=6", "train.seed=3", ema_set))
    full = train(cfg, tmp_path / "full", progress=False)
    train(cfg, tmp_path / "cut", max_steps=3, progress=False)
    first = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=False)
    assert first["step"] == 3
    resumed = train(load_config(tmp_path / "cut" / "config.yaml"), tmp_path / "cut", resume=True,
                      progress=False)
    assert full.step == resumed.step == 6
    assert state_equal(full.model.state_dict(), resumed.model.state_dict())
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=False)
    assert state_equal(a["model"], b["model"])
    if ema:  # the checkpoint's model is the average; the raw weights resume the run
        assert state_equal(a["model_raw"], b["model_raw"]) and a["ema_updates"] == 6
        assert not state_equal(a["model"], a["model_raw"])
    assert a["sampler"] == b["sampler"] and a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 6
    rows = [json.loads(x) for x in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    full_rows = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [r["step"] for r in full_rows]
    assert [r.get("loss") for r in rows] == [r.get("loss") for r in full_rows]
    for name in ("config.yaml", "normalizer.json", "metrics.csv"):
        assert (tmp_path / "cut" / name).is_file()
    header = (tmp_path / "cut" / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("step,epoch,lr,loss")


def test_anchored_run_resumes_exactly_and_predicts_from_its_bank(scene, tmp_path):
    from transcamp.evaluate import evaluate_run

    root, cache = scene
    cfg = load_config("synth", tiny_overrides(root, cache, "train.steps=4", "model.anchor=retrieval",
                                              "train.anchor_exclude=1", "train.anchor_topk=2"))
    full = train(cfg, tmp_path / "full", progress=False)
    train(cfg, tmp_path / "cut", max_steps=2, progress=False)
    resumed = train(load_config(tmp_path / "cut" / "config.yaml"), tmp_path / "cut", resume=True, progress=False)
    assert state_equal(full.model.state_dict(), resumed.model.state_dict())
    parts = load_parts(cfg, cache_root(cfg), "cpu", False)
    ckpt = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)
    assert torch.equal(ckpt["model"]["anchor_feat"], parts[0].train_feats[0].float())
    assert ckpt["model"]["anchor_pose"].shape == (len(parts[0].train), 7)
    ev = evaluate_run(tmp_path / "full", out_dir=tmp_path / "eval", device="cpu", graph_plot=False, progress=False)
    assert np.isfinite(ev.t).all() and len(ev.names) == len(parts[0].test)
    with pytest.raises(TransCampError, match="anchor_exclude"):
        load_config("synth", tiny_overrides(root, cache, "train.anchor_exclude=-1"))
    triangulating = tiny_overrides(root, cache, "train.steps=1", "model.anchor=retrieval", "model.anchor_geometry=true",
                                   "model.anchor_triangulate=3", "train.anchor_topk=2")
    with pytest.raises(TransCampError, match="needs train.anchor_topk >= 3"):
        train(load_config("synth", triangulating), tmp_path / "tri", progress=False)


def test_run_folder_guards(scene, tmp_path):
    root, cache = scene
    cfg = load_config("synth", tiny_overrides(root, cache, "train.steps=1"))
    with pytest.raises(TransCampError, match="--resume.*does not exist"):
        train(cfg, tmp_path / "none", resume=True, progress=False)
    train(cfg, tmp_path / "once", progress=False)
    with pytest.raises(TransCampError, match="already holds a run"):
        train(cfg, tmp_path / "once", progress=False)


def test_nonfinite_loss_names_step_and_frames(scene, tmp_path, monkeypatch):
    from transcamp.loss import GraphLoss

    root, cache = scene
    calls = {"n": 0}
    real_forward = GraphLoss.forward

    def poisoned(self, out, batch):
        total, terms = real_forward(self, out, batch)
        calls["n"] += 1
        if calls["n"] == 3:
            terms = dict(terms, abs_trans=terms["abs_trans"] * float("nan"))
            total = total * float("nan")
        return total, terms

    monkeypatch.setattr(GraphLoss, "forward", poisoned)
    cfg = load_config("synth", tiny_overrides(root, cache))
    with pytest.raises(TransCampError) as err:
        train(cfg, tmp_path / "nan", progress=False)
    msg = str(err.value)
    assert "non-finite loss at step 3" in msg and "abs_trans=nan" in msg
    assert "seq-" in msg and "frame-" in msg


def test_init_from_copies_weights_not_optimizer(scene, tmp_path):
    root, cache = scene
    base = load_config("synth", tiny_overrides(root, cache, "train.steps=3"))
    pre = train(base, tmp_path / "pre", progress=False)
    tiny_lr = ["train.steps=1", "optim.lr_start=1e-20", "optim.lr_end=1e-20", "optim.name=sgd"]
    fine = train(load_config("synth", tiny_overrides(root, cache, *tiny_lr)), tmp_path / "fine",
                   init_from=tmp_path / "pre" / "checkpoint.pt", progress=False)
    for k, v in pre.model.state_dict().items():
        assert torch.allclose(v, fine.model.state_dict()[k], atol=1e-12), k
    ckpt = torch.load(tmp_path / "fine" / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == 1
    bigger = load_config("synth", tiny_overrides(root, cache, "model.hidden_dim=32"))
    with pytest.raises(TransCampError, match="--init-from.*do not fit"):
        train(bigger, tmp_path / "bad", init_from=tmp_path / "pre", progress=False)


def test_cli_train_and_errors(scene, tmp_path, capsys):
    from transcamp.cli import main

    root, cache = scene
    sets = [a for o in tiny_overrides(root, cache, "train.steps=2") for a in ("--set", o)]
    out = tmp_path / "cli"
    assert main(["train", "--config", "synth", "--out", str(out), "--variant", "posenet", "--no-progress",
                 *sets]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 2 and "test_median_translation_error" in summary
    assert yaml.safe_load((out / "config.yaml").read_text())["model"]["variant"] == "posenet"
    assert main(["train", "--config", "synth", "--out", str(tmp_path / "x"), "--set", "train.nope=1"]) == 2
    assert "train.nope" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "y"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_retrieval_variant_stores_training_set(scene, tmp_path):
    root, cache = scene
    cfg = load_config("synth", tiny_overrides(root, cache, "model.variant=retrieval"))
    result = train(cfg, tmp_path / "ret", progress=False)
    ckpt = torch.load(tmp_path / "ret" / "checkpoint.pt", weights_only=False)
    assert ckpt["variant"] == "retrieval" and ckpt["step"] == 0
    assert ckpt["retrieval"]["descriptors"].shape[0] == ckpt["retrieval"]["q"].shape[0]
    assert np.isfinite(result.metrics["test_median_translation_error"])


@pytest.mark.slow
def test_training_reduces_heldout_error(scene, tmp_path):
    """A short transcamp run beats the untrained model on the held-out sequence."""
    from transcamp.metrics import pose_errors
    from transcamp.predict import predict_frames

    root, cache = scene
    cfg = load_config("synth", [f"data.root={root}", f"cache.dir={cache}", "graph.window=4",
                                  "graph.max_keypoints=256", "graph.long_side=200", "train.steps=300",
                                  "train.eval_every=1000", "train.checkpoint_every=1000"])
    result = train(cfg, tmp_path / "learn", progress=False)
    parts = load_parts(cfg, cache_root(cfg), "cpu", progress=False)
    seed_everything(0)
    untrained = build_network("transcamp", model_config(cfg), parts[0].train_feats.shape[-1])
    part = parts[0]
    q, t, _ = predict_frames(untrained, part.test, part.graph, part.test_feats, part.normalizer, 4)
    te0, re0 = pose_errors(q, t, np.stack([f.q for f in part.test]), np.stack([f.t for f in part.test]))
    te1 = result.metrics["test_median_translation_error"]
    re1 = result.metrics["test_median_rotation_error_deg"]
    print(f"untrained {np.median(te0):.3f} / {np.median(re0):.1f} deg -> trained {te1:.3f} / {re1:.1f} deg")
    assert re1 < 0.5 * np.median(re0)
    assert te1 < np.median(te0)


@pytest.mark.parametrize("name", ["adamw", "adam"])
def test_adam_is_fused_where_torch_has_it_and_steps_as_the_per_tensor_loop(name):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.ReLU(), torch.nn.LayerNorm(8), torch.nn.Linear(8, 3))
    ref, start = copy.deepcopy(net), copy.deepcopy(net)
    opt = build_optimizer(param_groups(net), {"name": name, "lr_start": 1e-2, "weight_decay": 1e-2})
    cls = torch.optim.AdamW if name == "adamw" else torch.optim.Adam
    loop = cls(ref.parameters(), lr=1e-2, weight_decay=1e-2, foreach=False)
    major, minor = (int(v) for v in torch.__version__.split(".")[:2])
    assert bool(opt.defaults.get("fused")) == ((major, minor) >= (2, 4))
    for _ in range(30):
        x = torch.randn(16, 6)
        for model, o in ((net, opt), (ref, loop)):
            o.zero_grad()
            model(x).pow(2).mean().backward()
            o.step()
    for p, q in zip(net.parameters(), ref.parameters()):
        torch.testing.assert_close(p, q, atol=1e-5, rtol=1e-4)
    assert not torch.allclose(net[0].weight, start[0].weight, atol=1e-3)   # (it did move)


# --------------------------------------------------------------------------- run folders


def test_out_holding_another_run_or_other_files_needs_force(scene, tmp_path):
    root, cache = scene
    cfg = load_config("synth", tiny_overrides(root, cache, "train.steps=1"))
    run_dir = tmp_path / "other"
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text("another: run\n")
    (run_dir / "metrics.jsonl").write_text('{"step": 7, "loss": 1.0}\n')
    with pytest.raises(TransCampError, match="holds another run .*--force"):
        train(cfg, run_dir, progress=False)
    assert (run_dir / "config.yaml").read_text() == "another: run\n" and (run_dir / "metrics.jsonl").stat().st_size
    train(cfg, run_dir, progress=False, force=True)
    assert yaml.safe_load((run_dir / "config.yaml").read_text()) == cfg
    assert {json.loads(r)["step"] for r in (run_dir / "metrics.jsonl").read_text().splitlines()} == {1}
    (run_dir / "checkpoint.pt").unlink()  # as if cut short before its first checkpoint: the same run starts again
    train(cfg, run_dir, progress=False)
    data = tmp_path / "data"
    data.mkdir()
    (data / "notes.txt").write_text("mine")
    with pytest.raises(TransCampError, match="holds 'notes.txt', not a run"):
        train(cfg, data, progress=False)


def test_the_config_file_is_never_replaced(scene, tmp_path, capsys):
    from transcamp.cli import main

    root, cache = scene
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text(yaml.safe_dump(load_config("synth", tiny_overrides(root, cache))))
    assert main(["train", "--config", str(run_dir / "config.yaml"), "--out", str(run_dir), "--force"]) == 2
    assert "writing config.yaml there would replace the input file" in capsys.readouterr().err
    assert (run_dir / "config.yaml").is_file()


def test_a_second_train_into_a_locked_run_folder_is_refused(scene, tmp_path, capsys):
    import subprocess
    import sys

    from transcamp.cli import main

    root, cache = scene
    run_dir = tmp_path / "run"
    code = ("import sys; from pathlib import Path; from transcamp.io import folder_lock\n"
            "with folder_lock(Path(sys.argv[1]), '--out'):\n print('held', flush=True)\n sys.stdin.read()")
    holder = subprocess.Popen([sys.executable, "-c", code, str(run_dir)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        sets = [a for o in tiny_overrides(root, cache, "train.steps=1") for a in ("--set", o)]
        assert main(["train", "--config", "synth", "--out", str(run_dir), "--no-progress", *sets]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and f"--out {run_dir}: in use by pid {holder.pid}" in lines[0], lines
        assert sorted(p.name for p in run_dir.iterdir()) == [".transcamp.lock"]  # nothing written
    finally:
        holder.communicate("")
    assert main(["train", "--config", "synth", "--out", str(run_dir), "--no-progress", *sets]) == 0  # released


def test_resume_drops_a_metrics_row_cut_short_and_names_a_damaged_one(scene, tmp_path, capsys):
    from transcamp.training.logs import MetricsLog

    root, cache = scene
    cfg = load_config("synth", tiny_overrides(root, cache, steps=3))
    run_dir = tmp_path / "cut"
    train(cfg, run_dir, max_steps=2, progress=False)
    metrics = run_dir / "metrics.jsonl"
    with open(metrics, "a") as fh:
        fh.write('{"step": 3, "lo')  # a kill, or a full disk, in the middle of an append
    result = train(load_config(run_dir / "config.yaml"), run_dir, resume=True, progress=False)
    assert result.step == 3 and "dropped its last row, cut short" in capsys.readouterr().err
    assert [json.loads(r)["step"] for r in metrics.read_text().splitlines()][:3] == [1, 2, 3]
    metrics.write_text('{"step": 1}\n{"step": 2, "lo\n{"step": 3}\n')
    with pytest.raises(TransCampError, match=r"metrics.jsonl, line 2: not a metrics row"):
        MetricsLog(run_dir, True, resume_step=3)
