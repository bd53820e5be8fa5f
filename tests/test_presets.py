"""Presets on one typed configuration: the capture specs and packaged configs that name a preset resolve to
the configs they resolved to with their override lists (the loader of the last commit without presets, read
with git),
the model section's defaults are the ones ``ModelConfig`` had, and every model key is checked at load."""

from __future__ import annotations

import ast
import shutil
import subprocess
import types
from pathlib import Path

import pytest
import yaml

from transcamp.bench.captures import load_spec, packaged_names
from transcamp.config import CONFIG_DIR, load_config, load_preset, preset_names
from transcamp.config_keys import BACKBONE_MODEL_KEYS, DEFAULTS, MODEL_CHECKS
from transcamp.errors import TransCampError
from transcamp.model.build import check_model_section
from transcamp.model.network import ModelConfig

REPO = Path(__file__).resolve().parents[1]
# the sets of the Makefile's bench-accuracy target (skip: k - 1 of each capture's every-k-th protocol)
BENCH_SETS = ["train.steps=1200", "loss.rho=l1", "graph.two_view=true"]  # (and --test-skip 1)
# the benchmark's settings the fox and kitti configs carry since the presets (the spec of a capture split every
# k-th frame on fox's config sets graph.skip k - 1 itself): keys -> value for a split of every k-th frame
BEST_KNOWN = {("graph", "skip"): lambda k: k - 1, ("train", "steps"): lambda k: 1200,
              ("loss", "rho"): lambda k: "l1", ("localize", "skip"): lambda k: 1}
BEST_KNOWN_CONFIGS = ("fox", "kitti")
# presets changed since, each on validation splits (BENCHMARKS.md): preset -> {(section, key): value now}
PRESET_CHANGES = {"walk": {("model", "anchor_ray_weights"): "learned", ("model", "correction_scale"): 0.0}}


def _git(*args: str) -> subprocess.CompletedProcess:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True)


def before_presets() -> str:
    """The last commit without presets: the parent of the first commit that added them, or HEAD."""
    first = _git("rev-list", "--reverse", "HEAD", "--", "transcamp/configs/presets").stdout.split()
    return f"{first[0]}^" if first else "HEAD"


def git_before(path: str) -> str:
    """The text of ``path`` at :func:`before_presets` (skips where the checkout has no git history)."""
    done = _git("show", f"{before_presets()}:{path}")
    if done.returncode != 0:
        pytest.skip(f"no {path} before the presets: {done.stderr.strip()}")
    return done.stdout


# model keys added after the presets: their defaults keep the behaviour of before (e.g. no gate)
MODEL_KEYS_ADDED_SINCE = ("correction_gate", "anchor_ray_weights")


@pytest.fixture(scope="module")
def before(tmp_path_factory) -> types.SimpleNamespace:
    """The config loader before the presets (its config.py and packaged configs) and ModelConfig's defaults."""
    folder = tmp_path_factory.mktemp("before-presets")
    names = _git("ls-tree", "--name-only", before_presets(), "transcamp/configs/").stdout.split()
    (folder / "configs").mkdir()
    for name in names:
        if name.endswith(".yaml"):
            (folder / "configs" / Path(name).name).write_text(git_before(name))
    module = types.ModuleType("before_config")
    module.__file__ = str(folder / "config.py")
    exec(compile(git_before("transcamp/config.py"), module.__file__, "exec"), module.__dict__)
    tree = ast.parse(git_before("transcamp/model/network.py"))
    cls = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == "ModelConfig")
    defaults = {n.target.id: ast.literal_eval(n.value) for n in cls.body if isinstance(n, ast.AnnAssign) and n.value}
    defaults.update({k: DEFAULTS["model"][k] for k in MODEL_KEYS_ADDED_SINCE})
    return types.SimpleNamespace(load_config=module.load_config, model_defaults=defaults, folder=folder)


def completed(cfg: dict, model_defaults: dict) -> dict:
    """A config of the last commit's loader with its model section completed as ModelConfig completed it
    (and any key added since with its default: such a key did not exist, so nothing set it)."""
    model = {k: v for k, v in model_defaults.items() if k not in BACKBONE_MODEL_KEYS}
    out = {**{s: v for s, v in DEFAULTS.items() if s != "data"}, **cfg, "model": {**model, **cfg["model"]}}
    return {s: {**DEFAULTS[s], **v} if isinstance(v, dict) and s in DEFAULTS and s != "data" else v
            for s, v in out.items()}


def test_model_defaults_live_in_the_config_and_are_the_old_model_configs(before):
    assert DEFAULTS["model"] == {k: v for k, v in before.model_defaults.items() if k not in BACKBONE_MODEL_KEYS}
    assert ModelConfig().to_dict() == before.model_defaults
    assert set(MODEL_CHECKS) == set(DEFAULTS["model"])


@pytest.mark.parametrize("bench_sets", [False, True], ids=["spec", "spec+make"])
@pytest.mark.parametrize("name", packaged_names())
def test_each_capture_spec_resolves_as_before(name, bench_sets, before, tmp_path):
    before_spec = tmp_path / f"{name}.yaml"
    before_spec.write_text(git_before(f"transcamp/bench/captures/{name}.yaml"))
    old, new = load_spec(before_spec), load_spec(name)
    assert (old.format, old.root, old.scene, old.split, old.config) == (new.format, new.root, new.scene, new.split,
                                                                        new.config)
    sets = [*BENCH_SETS, f"graph.skip={new.split - 1}"] if bench_sets and isinstance(new.split, int) else []
    data = tmp_path / "data"
    resolved = completed(before.load_config(old.config, [*old.data_sets(data), *old.overrides, *sets]),
                         before.model_defaults)
    now = new.resolve(data, sets)
    if not bench_sets and now["model"]["anchor_geometry"]:
        # the anchors' two-view poses exist only with graph.two_view, which the bench's command set (and the
        # presets now do): without it the spec alone started from the anchors' own poses
        assert (resolved["graph"]["two_view"], now["graph"]["two_view"]) == (new.name == "synth", True)
        resolved["graph"]["two_view"] = True
    if new.config in BEST_KNOWN_CONFIGS:
        for (section, key), value in BEST_KNOWN.items():
            assert now[section][key] == value(new.split), (section, key)
            resolved[section][key] = value(new.split)
    for (section, key), value in PRESET_CHANGES.get(new.preset, {}).items():
        assert now[section][key] == value, (section, key)
        resolved[section][key] = value
    assert now == resolved
    if name != "synth":
        assert new.preset in preset_names() and len(new.overrides) < len(old.overrides)


def test_packaged_configs_change_only_by_their_presets(before):
    for path in sorted(CONFIG_DIR.glob("*.yaml")):
        old = completed(before.load_config(path.stem, ["data.root=/x"]), before.model_defaults)
        after = load_config(path.stem, ["data.root=/x"])
        name = yaml.safe_load(path.read_text()).get("preset")
        changed = {(s, k) for s in after if isinstance(after[s], dict) for k in after[s] if after[s][k] != old[s][k]}
        if path.stem in BEST_KNOWN_CONFIGS:
            every = after["data"]["split_every"]
            assert {(s, k): after[s][k] for s, k in BEST_KNOWN} == {sk: v(every) for sk, v in BEST_KNOWN.items()}
            changed -= set(BEST_KNOWN)
        preset = load_preset(name) if name else {}
        assert changed <= {(s, k) for s in preset for k in preset[s]}, path.name
        for section, key in changed:
            assert after[section][key] == preset[section][key]
    assert yaml.safe_load((CONFIG_DIR / "synth.yaml").read_text())["preset"] == "room"
    assert load_config("fox", ["data.root=/x"])["model"]["anchor_triangulate"] == 8
    assert load_config("kitti", ["data.root=/x"])["model"]["anchor_translation"] == "regressed"


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_builds_a_model_with_every_packaged_config(name):
    assert set(preset_names()) >= {"orbit", "walk", "drive", "room", "photos"}
    for path in sorted(CONFIG_DIR.glob("*.yaml")):
        cfg = load_config(path.stem, ["data.root=/x", f"preset={name}"])
        for section, values in load_preset(name).items():
            for key, value in values.items():
                if key not in yaml.safe_load(path.read_text()).get(section, {}):
                    assert cfg[section][key] == value, (path.name, section, key)
        check_model_section(cfg)


def test_preset_lies_under_the_file_and_is_replaced_by_a_spec_or_a_set(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("preset: orbit\ndata: {format: nerf, root: /x}\nmodel: {anchor_votes: 3}\n")
    cfg = load_config(path)
    assert cfg["model"]["anchor_votes"] == 3 and cfg["model"]["anchor_triangulate"] == 8
    drive = load_config(path, ["preset=drive"])
    assert drive["model"]["anchor_translation"] == "regressed" and drive["model"]["anchor_triangulate"] == 0
    assert load_config(path, preset="photos")["model"]["anchor"] == "none"
    assert load_config(path, ["preset=drive"], preset="photos")["model"]["anchor"] == "retrieval"
    assert "preset" not in cfg


def test_unknown_presets_and_preset_files_are_one_line_errors(tmp_path, monkeypatch):
    path = tmp_path / "mine.yaml"
    path.write_text("preset: orbitt\ndata: {format: nerf, root: /x}\n")
    with pytest.raises(TransCampError, match=r"mine\.yaml: preset: unknown preset 'orbitt' \(one of .*orbit"):
        load_config(path)
    with pytest.raises(TransCampError, match=r"--set preset=\.\./fox: unknown preset"):
        load_config("fox", ["data.root=/x", "preset=../fox"])
    spec = tmp_path / "cap.yaml"
    spec.write_text("name: cap\nformat: nerf\nroot: /x\nsplit: {every: 4}\nconfig: fox\npreset: nope\n"
                    "recall: {translation: 1, rotation_deg: 5}\n")
    with pytest.raises(TransCampError, match=r"cap\.yaml: preset: unknown preset 'nope'"):
        load_spec(spec)
    presets = tmp_path / "presets"
    presets.mkdir()
    (presets / "bad.yaml").write_text("data: {root: /x}\n")
    (presets / "typo.yaml").write_text("model: {anchr: retrieval}\n")
    monkeypatch.setattr("transcamp.config.PRESET_DIR", presets)
    with pytest.raises(TransCampError, match=r"bad\.yaml: a preset holds settings for any capture, not 'data'"):
        load_config("fox", ["data.root=/x", "preset=bad"])
    with pytest.raises(TransCampError, match="model.anchr"):
        load_config("fox", ["data.root=/x", "preset=typo"])


# a wrong value of every model key: the old loader took each of them, and training failed later or never
BAD = {"variant": "nope", "hidden_dim": 3, "heads": 0, "mpnn_layers": -1, "graph_layers": 1.5, "temporal_layers": "x",
       "attention_scope": "local", "use_corr": "maybe", "use_fmap": 1, "norm": "group", "ffn_mult": 0, "dropout": 1.0,
       "edge_head": "both", "input_norm": "l1", "anchor": "nearest", "anchor_votes": 0, "anchor_frame": "anchor",
       "anchor_geometry": "true-ish", "anchor_triangulate": 1, "anchor_ray_sigma_deg": -1.0,
       "anchor_translation": "anchor", "correction_scale": 1.5, "correction_threshold": -0.1,
       "correction_gate": "open", "anchor_ray_weights": "weighted"}


@pytest.mark.parametrize("key", sorted(DEFAULTS["model"]))
def test_every_model_key_is_checked_when_the_config_loads(key):
    assert set(BAD) == set(DEFAULTS["model"])
    text = f"model.{key}={BAD[key]}"
    with pytest.raises(TransCampError) as err:
        load_config("synth", ["data.root=/x", text])
    message = str(err.value)
    assert message.startswith(f"--set {text}: ") and f"model.{key}" in message and "\n" not in message
    with pytest.raises(TransCampError, match=key):
        ModelConfig(backbone="none", feature_dim=8, **{key: BAD[key]})


def test_unknown_and_backbone_keys_in_the_model_section(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text("data: {format: nerf, root: /x}\nmodel: {hiden_dim: 32}\n")
    with pytest.raises(TransCampError, match=r"typo\.yaml: unknown config key 'model\.hiden_dim' \(known: .*hidden"):
        load_config(path)
    with pytest.raises(TransCampError, match=r"--set model.freeze=none: model.freeze: the backbone is set in the "
                                             r"backbone section"):
        load_config("fox", ["data.root=/x", "model.freeze=none"])


def test_anchored_presets_match_their_anchors_two_view(synth_scene, tmp_path):
    """``graph.two_view`` gives the windows' edges their two-view poses (anchor pairs get theirs whatever it
    says: ``anchors._match_pairs``); the anchored presets set it, as their validation figures had it."""
    from transcamp.datasets import load_dataset
    from transcamp.graph.prepare import prepare_graph_cache

    frames = load_dataset("7scenes", synth_scene).split("train")[:2]
    pair = [(frames[0].name, frames[1].name)]
    for name in preset_names():
        cfg = load_config("fox", ["data.root=/x", f"preset={name}"])
        if cfg["model"]["anchor_geometry"]:
            assert cfg["graph"]["two_view"], name
    graph = {**load_config("synth", ["data.root=/x"])["graph"], "long_side": 200, "max_keypoints": 256}
    for two_view in (False, True):
        cache = prepare_graph_cache(frames, tmp_path / str(two_view), {**graph, "two_view": two_view},
                                    progress=False, pairs=pair, summary=False)
        assert (cache.match(*pair[0]).rel_init is not None) is two_view
