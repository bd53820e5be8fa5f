"""`transcamp pretrain`: rooms rendered once, one run over all of them, resumed, and usable by --init-from."""

import json

import pytest

from tests.helpers import tiny_overrides
from transcamp.config import load_config
from transcamp.errors import TransCampError
from transcamp.pretrain import pretrain, pretrain_config, render_rooms
from transcamp.runs import checkpoint_step
from transcamp.training.loop import train

ROOMS = dict(sequences=2, frames=6)  # one training and one held-out walk per room


def _sets(tmp_path, steps=3):
    return tiny_overrides(tmp_path / "unused", tmp_path / "unused-cache", steps=steps)


def test_pretrain_resumes_and_feeds_init_from(tmp_path, synth_scene):
    out = tmp_path / "pre"
    roots = render_rooms(out, 2, 1000, progress=False, **ROOMS)
    cfg = pretrain_config("synth", _sets(tmp_path), roots, out / "cache")
    assert [d["root"] for d in cfg["data"]] == [str(r.absolute()) for r in roots]
    train(cfg, out / "run", max_steps=1, progress=False)  # an interrupted pretraining
    stamp = (roots[0] / "synth.json").stat().st_mtime_ns
    summary = pretrain(out, 2, overrides=_sets(tmp_path), progress=False, **ROOMS)
    assert summary["training"] == "resumed from step 1" and checkpoint_step(out / "run") == 3
    assert (roots[0] / "synth.json").stat().st_mtime_ns == stamp  # the rooms were not rendered again
    assert json.loads((out / "pretrain.json").read_text())["train_frames"] == 2 * 6
    assert pretrain(out, 2, overrides=_sets(tmp_path), progress=False, **ROOMS)["training"] == "reused (step 3)"
    with pytest.raises(TransCampError, match="other settings"):
        pretrain(out, 2, overrides=_sets(tmp_path, steps=5), progress=False, **ROOMS)
    scene_cfg = load_config("synth", tiny_overrides(synth_scene, tmp_path / "cache", steps=1))
    result = train(scene_cfg, tmp_path / "scene", init_from=out / "run", progress=False)
    assert result.step == 1


def test_bad_counts_name_the_option(tmp_path):
    with pytest.raises(TransCampError, match="--rooms"):
        pretrain(tmp_path, 0, progress=False)
    with pytest.raises(TransCampError, match="--sequences"):
        pretrain(tmp_path, 1, sequences=1, progress=False)
