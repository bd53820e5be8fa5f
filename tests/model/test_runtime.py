"""The frozen backbone in ONNX Runtime / OpenVINO: same features as PyTorch, cached export, choice and fallback."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from transcamp.config import load_config
from transcamp.embeddings import BackboneEncoder, cache_key, compute_embeddings
from transcamp.errors import TransCampError
from transcamp.model import build_backbone
from transcamp.model import runtime as rt

NAME = "efficientnet_lite0"


def images(seed: int, size=(341, 256), n: int = 3) -> list[np.ndarray]:
    """Smooth random uint8 images (a natural-image-like spectrum, not white noise)."""
    g = torch.Generator().manual_seed(seed)
    w, h = size
    small = torch.rand(n, 3, h // 16, w // 16, generator=g)
    big = torch.nn.functional.interpolate(small, size=(h, w), mode="bicubic", align_corners=False)
    return list((big.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy())


@pytest.fixture(scope="module")
def export_folder(tmp_path_factory):
    return tmp_path_factory.mktemp("backbones")


@pytest.fixture(scope="module")
def torch_encoder():
    return BackboneEncoder(NAME, "imagenet", runtime="torch", threads=1)


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_runtime_features_match_pytorch(runtime, export_folder, torch_encoder):
    pytest.importorskip(runtime)
    pytest.importorskip("onnx")
    enc = BackboneEncoder(NAME, "imagenet", runtime=runtime, threads=1, export_folder=export_folder)
    assert enc.runtime == runtime and enc.net is None
    for seed, size in ((0, (341, 256)), (1, (845, 256)), (2, (256, 341))):  # one export, any image size
        batch = images(seed, size)
        ref, out = torch_encoder.encode(batch), enc.encode(batch)
        assert out.dtype == torch.float32 and out.shape == ref.shape == (3, 1280)
        assert float((out - ref).abs().max()) <= rt.ATOL, (runtime, size)
    exports = list(export_folder.glob(f"{NAME}-imagenet-*-v{rt.EXPORT_VERSION}.onnx"))
    assert len(exports) == 1 and exports[0].with_suffix(".json").is_file()


def test_cached_export_is_reused_and_keyed_by_weights_file(export_folder, tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")

    def no_build():
        raise AssertionError("the cached export should be used")

    rt.load_runtime_backbone(NAME, "imagenet", "onnxruntime", lambda: build_backbone(NAME, "imagenet"),
                             folder=export_folder)
    rt.load_runtime_backbone(NAME, "imagenet", "onnxruntime", no_build, folder=export_folder)
    # a local weights file is accepted; its export is keyed by the file's content
    net = build_backbone(NAME, "random", warn_random=False)
    path = tmp_path / "lite0.pth"
    torch.save(net.body.state_dict(), path)
    first = rt.weights_id(NAME, str(path))
    assert first.startswith("file-") and first != rt.weights_id(NAME, "imagenet")
    with torch.no_grad():
        net.body._conv_stem.weight.add_(1.0)
    torch.save(net.body.state_dict(), path)
    assert rt.weights_id(NAME, str(path)) != first
    assert rt.weights_id(NAME, "random") is None
    with pytest.raises(TransCampError, match="does not exist"):
        rt.weights_id(NAME, str(tmp_path / "missing.pth"))


def test_runtime_choice(monkeypatch):
    monkeypatch.delenv(rt.ENV_RUNTIME, raising=False)
    assert rt.resolve_runtime("torch") == "torch"
    assert rt.resolve_runtime("auto", "cuda") == "torch"  # CUDA stays in PyTorch (AMP)
    assert rt.resolve_runtime("onnxruntime", "cuda:0") == "torch"
    assert rt.resolve_runtime("auto", weights="random") == "torch"
    installed = {"onnxruntime": True, "openvino": False, "torch": True}
    monkeypatch.setattr(rt, "installed", lambda name: installed[name])
    assert rt.resolve_runtime(None) == "onnxruntime"
    installed["openvino"] = True
    assert rt.resolve_runtime("auto") == rt.AUTO_ORDER[0]
    monkeypatch.setenv(rt.ENV_RUNTIME, "torch")
    assert rt.resolve_runtime(None) == "torch"
    assert rt.resolve_runtime("auto") == "torch"  # the config's default gives way to the variable
    assert rt.resolve_runtime("onnxruntime") == "onnxruntime"  # a runtime named in the config does not
    installed.update(onnxruntime=False, openvino=False)
    monkeypatch.delenv(rt.ENV_RUNTIME)
    assert rt.resolve_runtime("auto") == "torch"  # nothing installed: PyTorch
    with pytest.raises(TransCampError, match="backbone.runtime=openvino: the package openvino"):
        rt.resolve_runtime("openvino")
    with pytest.raises(TransCampError, match="backbone.runtime: unknown runtime 'tensorrt'"):
        rt.resolve_runtime("tensorrt")
    monkeypatch.setenv(rt.ENV_THREADS, "3")
    assert rt.resolve_threads(None) == 3 and rt.resolve_threads(2) == 2
    monkeypatch.setenv(rt.ENV_THREADS, "x")
    with pytest.raises(TransCampError, match=rt.ENV_THREADS):
        rt.resolve_threads(None)


def test_failed_export_falls_back_to_pytorch_only_for_auto(monkeypatch, tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    monkeypatch.delenv(rt.ENV_RUNTIME, raising=False)
    monkeypatch.setattr(rt, "AUTO_ORDER", ("onnxruntime",))

    def broken(backbone):
        raise rt.ExportFailed("backbone export to ONNX failed: test")

    monkeypatch.setattr(rt, "export_onnx_bytes", broken)
    with pytest.warns(UserWarning, match="running it in PyTorch"):
        enc = BackboneEncoder(NAME, "imagenet", runtime="auto", export_folder=tmp_path)
    assert enc.runtime == "torch" and enc.encode(images(0, (96, 64), 1)).shape == (1, 1280)
    with pytest.raises(TransCampError, match="export to ONNX failed"):
        BackboneEncoder(NAME, "imagenet", runtime="onnxruntime", export_folder=tmp_path)


def test_cache_key_does_not_name_the_runtime(tmp_path, monkeypatch, torch_encoder):
    """Features cached by one runtime serve every other (the cache key is unchanged)."""

    class F:
        def __init__(self, name, image):
            self.name, self.image = name, image

    frames = []
    for i, img in enumerate(images(3, (128, 96), 2)):
        path = tmp_path / f"{i}.png"
        cv2.imwrite(str(path), img[..., ::-1])
        frames.append(F(f"{i}.png", path))
    feats = compute_embeddings(frames, tmp_path / "c", NAME, "imagenet", 96, progress=False, encoder=torch_encoder)
    assert (tmp_path / "c" / "embeddings" / cache_key(NAME, "imagenet", 96)).is_dir()
    monkeypatch.setenv(rt.ENV_RUNTIME, "openvino")  # not used: everything is cached
    again = compute_embeddings(frames, tmp_path / "c", NAME, "imagenet", 96, progress=False)
    assert torch.equal(feats, again)


def test_config_keys_are_validated():
    cfg = load_config("synth", ["data.root=/tmp"])
    assert cfg["backbone"]["runtime"] == "auto" and cfg["backbone"]["threads"] is None
    assert cfg["graph"]["workers"] is None and cfg["train"]["threads"] == 1
    for text, key in (("backbone.runtime=tensorrt", "backbone.runtime"), ("backbone.threads=0", "backbone.threads"),
                      ("graph.workers=1.5", "graph.workers")):
        with pytest.raises(TransCampError, match=f"--set {text}: {key}"):
            load_config("synth", ["data.root=/tmp", text])
    assert load_config("synth", ["data.root=/tmp", "backbone.runtime=openvino"])["backbone"]["runtime"] == "openvino"
