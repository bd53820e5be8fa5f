"""Random number generator state: seeding, and a snapshot that checkpoints store so a resumed run
continues exactly. The snapshot holds tensors and plain data only (``runs.load_checkpoint`` reads
checkpoints with ``weights_only=True``)."""

from __future__ import annotations

import random

import numpy as np
import torch


def rng_state() -> dict:
    """Python, NumPy, torch (and CUDA) generator states; NumPy's key array is stored as a tensor."""
    version, key, pos = random.getstate()
    kind, np_key, np_pos, has_gauss, cached = np.random.get_state()
    state = {"python": {"version": version, "state": list(key), "gauss": pos},
             "numpy": {"kind": kind, "key": torch.from_numpy(np_key.astype(np.int64)), "pos": int(np_pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    py, npy = state["python"], state["numpy"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss"]))
    np.random.set_state((npy["kind"], npy["key"].numpy().astype(np.uint32), npy["pos"], npy["has_gauss"],
                         npy["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)

