"""Backbones: the EfficientNet-Lite0 ImageNet weights load and see; freezing; weight files."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from transcamp.errors import TransCampError
from transcamp.model.backbones import build_backbone, lite0_weights_path
from transcamp.model.efficientnet_lite import EfficientNetLite0

FOX_CLASSES = {277, 278, 279, 280}  # red, kit, arctic, grey fox


def _image(path, size=224, box=None):
    im = Image.open(path).convert("RGB")
    if box is not None:
        im = im.crop(box)
    return np.asarray(im.resize((size, size), Image.BILINEAR), dtype=np.float32) / 255.0


def _tensor(images, mean, std):
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2)
    return (x - torch.tensor(mean)[:, None, None]) / torch.tensor(std)[:, None, None]


@pytest.fixture(scope="module")
def lite0():
    return build_backbone("efficientnet_lite0", "imagenet", "all")


def test_lite0_weights_load_strictly():
    net = EfficientNetLite0()
    state = torch.load(lite0_weights_path(), map_location="cpu", weights_only=True)
    result = net.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert sum(p.numel() for p in net.parameters()) == 4_652_008


def test_lite0_recognises_the_fox(lite0, shared_data):
    paths = sorted((shared_data / "fox" / "images").glob("*.jpg"))[:4]
    x = _tensor([_image(p) for p in paths], lite0.mean, lite0.std)
    with torch.no_grad():
        top = lite0.body(x).topk(3, dim=-1).indices
    assert all(FOX_CLASSES & set(row.tolist()) for row in top)


def test_pretrained_features_separate_images_random_ones_do_not(lite0, shared_data):
    fox = sorted((shared_data / "fox" / "images").glob("*.jpg"))[0]
    stairs = sorted((shared_data / "7scenes_sample").rglob("*.color.jpg"))[0]
    crops = [_image(fox, box=(0, 200, 1000, 1700)), _image(fox, box=(80, 300, 1080, 1800)), _image(stairs)]

    def gap(backbone):
        with torch.no_grad():
            f, _ = backbone(_tensor(crops, backbone.mean, backbone.std))
        f = torch.nn.functional.normalize(f, dim=-1)
        return float(f[0] @ f[1] - f[0] @ f[2])

    torch.manual_seed(0)
    with pytest.warns(UserWarning, match="RANDOM"):
        random = build_backbone("efficientnet_lite0", "random", "all")
    assert gap(lite0) > 0.2
    assert gap(lite0) > 3 * abs(gap(random))


def test_output_shapes_and_stats(lite0):
    pooled, fmap = lite0(torch.zeros(2, 3, 256, 341))
    assert pooled.shape == (2, 1280) and fmap.shape == (2, 112, 16, 22)
    assert lite0.out_dim == 1280 and lite0.fmap_dim == 112
    assert lite0.mean == (0.498, 0.498, 0.498)


@pytest.mark.parametrize("freeze", ["all", "partial", "none"])
def test_freeze_modes(freeze):
    with pytest.warns(UserWarning):
        bb = build_backbone("efficientnet_lite0", "random", freeze)
    trainable = {n.split(".")[1] + ("." + n.split(".")[2] if n.startswith("body._blocks") else "")
                 for n, p in bb.named_parameters() if p.requires_grad}
    if freeze == "all":
        assert not trainable
    elif freeze == "partial":
        assert trainable == {"_blocks.15", "_conv_head", "_bn1"}
    else:
        assert "_conv_stem" in trainable and "_fc" not in trainable
    bb.train()
    assert not bb.body._bn0.training and not bb.body._bn1.training  # ImageNet statistics kept by default
    assert bb.body._conv_head.training == (freeze != "all")
    with pytest.warns(UserWarning):
        tuned = build_backbone("efficientnet_lite0", "random", freeze, train_bn=True).train()
    assert tuned.body._bn0.training == (freeze == "none") and tuned.body._bn1.training == (freeze != "all")


def test_resnet_local_weights_file_and_errors(tmp_path):
    import torchvision

    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save({"state_dict": ref.state_dict()}, path)
    bb = build_backbone("resnet18", str(path), "partial")
    assert torch.equal(bb.body.net.conv1.weight, ref.conv1.weight)
    pooled, fmap = bb(torch.zeros(1, 3, 64, 64))
    assert pooled.shape == (1, 512) and fmap.shape == (1, 256, 4, 4) and bb.fmap_dim == 256
    assert {n.split(".")[2] for n, p in bb.named_parameters() if p.requires_grad} == {"layer4"}
    with pytest.raises(TransCampError, match="does not exist"):
        build_backbone("resnet18", str(tmp_path / "missing.pth"))
    torch.save({"weird": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(TransCampError, match="do not fit"):
        build_backbone("resnet18", str(tmp_path / "bad.pth"))
    with pytest.raises(TransCampError, match="unknown backbone"):
        build_backbone("vgg")
