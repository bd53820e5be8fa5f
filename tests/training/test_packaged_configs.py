"""Every packaged config trains with every model option it can be given, and localizes with the result:
anchors on and off, and mixed precision on and off (CPU autocast; CUDA where a GPU exists). The data of
each config is swapped for the synthetic test scene and its sizes shrunk; the model options are the config's.
"""

from __future__ import annotations

import pytest
import torch
from helpers import copy_test_images, tiny_overrides

from transcamp.config import CONFIG_DIR, load_config
from transcamp.localize import localize
from transcamp.posefile import read_poses
from transcamp.training.loop import train

CONFIGS = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
ANCHORED = ("model.anchor=retrieval", "model.anchor_geometry=true", "model.anchor_triangulate=2")
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _overrides(name: str, scene, cache, anchors: bool, amp: bool, device: str) -> list[str]:
    cfg = load_config(name, [])
    data = cfg["data"][0] if isinstance(cfg["data"], list) else cfg["data"]
    swap = ["data.format=7scenes", "data.scene=null"] + [f"data.{k}=null" for k in ("split_every", "holdout_every")
                                                          if data.get(k) is not None]
    backbone = [] if cfg["backbone"]["name"] == "efficientnet_lite0" else ["backbone.weights=random"]
    return [*swap, *backbone, *tiny_overrides(scene, cache, steps=3)[:-3], "train.eval_every=1000",
            f"train.device={device}", f"train.amp={str(amp).lower()}", f"train.amp_cpu={str(amp).lower()}",
            *(ANCHORED if anchors else ())]


@pytest.mark.filterwarnings("ignore:.*random.*:UserWarning")
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", CONFIGS)
def test_packaged_config_trains_with_anchors_and_amp_and_localizes(name, device, synth_scene, tmp_path):
    (tmp_path / "q").mkdir()
    queries = copy_test_images(tmp_path / "q", synth_scene, 4)
    for anchors, amp in ((True, True), (False, False)):
        run_dir = tmp_path / f"run-{anchors}-{amp}"
        cfg = load_config(name, _overrides(name, synth_scene, tmp_path / "cache", anchors, amp, device))
        assert cfg["train"]["amp"] is amp
        assert train(cfg, run_dir, progress=False).step == 3
        out = localize(run_dir, queries, tmp_path / f"poses-{anchors}-{amp}.txt", device=device, progress=False)
        table = read_poses(out.out)
        assert len(table.names) == 4
        assert torch.isfinite(torch.as_tensor(table.t)).all() and torch.isfinite(torch.as_tensor(table.q)).all()


@pytest.mark.filterwarnings("ignore:.*random.*:UserWarning")
@pytest.mark.parametrize("preset", sorted(p.stem for p in (CONFIG_DIR / "presets").glob("*.yaml")))
def test_every_preset_trains_with_amp_and_localizes(preset, synth_scene, tmp_path):
    """Each preset's own model options (walk: the learned ray weights) train under CPU autocast and localize."""
    (tmp_path / "q").mkdir()
    queries = copy_test_images(tmp_path / "q", synth_scene, 4)
    cfg = load_config("synth", [*_overrides("synth", synth_scene, tmp_path / "cache", False, True, "cpu"),
                                f"preset={preset}"])
    assert cfg["train"]["amp_cpu"] is True
    assert preset != "walk" or cfg["model"]["anchor_ray_weights"] == "learned"
    assert train(cfg, tmp_path / "run", progress=False).step == 3
    table = read_poses(localize(tmp_path / "run", queries, tmp_path / "poses.txt", device="cpu", progress=False).out)
    assert len(table.names) == 4 and torch.isfinite(torch.as_tensor(table.t)).all()
