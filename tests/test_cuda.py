"""What only a GPU can check: the network, the loss and the backbone on CUDA agree with the CPU,
and mixed precision trains. Skipped without CUDA; `scripts/gpu_check.py` runs them when a GPU is lent."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import random_batch

from transcamp.embeddings import BackboneEncoder
from transcamp.hardware import resolve_device
from transcamp.model import build_model

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")]


def _model():
    torch.manual_seed(0)
    return build_model("transcamp", backbone="none", feature_dim=24, hidden_dim=32, heads=4).eval()


def test_network_on_cuda_matches_cpu():
    batch = random_batch()
    model = _model()
    with torch.no_grad():
        ref = model(batch)
        out = model.to("cuda")({k: v.to("cuda") for k, v in batch.items()})
    for key in ("q", "t"):
        torch.testing.assert_close(out[key].cpu(), ref[key], atol=1e-4, rtol=1e-4)


def test_amp_training_step_is_finite_and_moves_the_weights():
    batch = {k: v.to("cuda") for k, v in random_batch().items()}
    model = _model().to("cuda").train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    with torch.autocast("cuda", dtype=torch.bfloat16):
        out = model(batch)
        loss = (out["t"] - batch["t_gt"]).abs().mean() + (1 - (out["q"] * batch["q_gt"]).sum(-1).abs()).mean()
    loss.backward()
    assert torch.isfinite(loss)
    opt.step()
    assert any(not torch.equal(a, p.detach()) for a, p in zip(before, model.parameters()))


def test_backbone_on_cuda_agrees_with_cpu_to_float16_rounding():
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (256, 341, 3), dtype=np.uint8) for _ in range(2)]
    cpu = BackboneEncoder("efficientnet_lite0", runtime="torch").encode(images)
    gpu_enc = BackboneEncoder("efficientnet_lite0", device="cuda")
    assert gpu_enc.runtime == "torch"  # CUDA stays in PyTorch (AMP)
    gpu = gpu_enc.encode(images)
    assert gpu.device.type == "cpu" and gpu.shape == cpu.shape
    assert float((gpu - cpu).abs().max()) <= 0.05 * float(cpu.abs().max())


def test_resolve_device_picks_the_gpu():
    assert resolve_device("auto").type == "cuda" and resolve_device("cuda").index is not None
