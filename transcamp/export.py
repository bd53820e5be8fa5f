"""`transcamp export`: a trained run's network as TorchScript or ONNX.

The exported module is the graph network that follows the frozen backbone, with positional
tensor inputs (``B`` windows padded to ``N`` nodes; both axes dynamic)::

    features  [B,N,C] float32   pooled backbone features (the run's backbone, see embeddings.py)
    node_mask [B,N]   bool      adj [B,N,N] float32      edge_mask [B,N,N] bool
    rel_init  [B,N,N,7] float32 order [B,N] int64
    corr      [B,N,N,Kc,4] float32, corr_mask [B,N,N,Kc] bool   (only when the model uses them)

and outputs ``q [B,N,4]`` (unit, w >= 0), ``t [B,N,3]`` **in world units** (the run's
``PoseNormalizer`` is folded in) and ``attention [B,N,N]``. With ``--with-backbone`` the first
input is ``images [B,N,3,H,W]`` float32 RGB in ``[0, 255]`` (the backbone's normalisation is
folded in) instead of ``features``. The input names, shapes and the run are recorded in the file
(TorchScript: extra file ``transcamp.json``; ONNX: metadata ``transcamp``). A run that
fine-tuned its backbone (``backbone.freeze`` partial or none) exports only ``--with-backbone``,
with its own fine-tuned weights.

The export is written to a temporary file next to ``--out``, checked there against the PyTorch
model on a random batch (and a second window size; ``--no-verify`` skips this, and the largest
difference is printed), and only then renamed to ``--out``: a failed check, a full disk or an
interrupt leaves ``--out`` as it was. ``--out`` must be named for its format (``.onnx`` for ONNX,
another suffix such as ``.pt`` for TorchScript: readers tell the format by it), and an existing
``--out`` is replaced only when it is an export (``--force``: any file but the run's own).
A retrieval run has no network, and is refused.
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import math
import warnings
import zipfile
from pathlib import Path
from typing import List, Tuple

import numpy as np
import torch
from torch import nn

from transcamp.cliargs import parse_size
from transcamp.errors import TransCampError
from transcamp.exported import network_path, write_network
from transcamp.io import OutputKind, atomic_path, check_output
from transcamp.model import build_backbone
from transcamp.model.runtime import cache_folder, part_path
from transcamp.poses import quat_to_matrix
from transcamp.preprocess import ImageNormalizer
from transcamp.runs import RUN_FILES, load_run, run_folder

FORMATS = ("torchscript", "onnx")
GRAPH_INPUTS = ["node_mask", "adj", "edge_mask", "rel_init", "order"]
CORR_INPUTS = ["corr", "corr_mask"]
ANCHOR_INPUTS = ["anchor_index", "anchor_geom"]
OUTPUTS = ["q", "t", "attention"]
ATOL = 1e-4


class ExportedNetwork(nn.Module):
    """Tensor-in/tensor-out wrapper of a TransCamP network (world-unit translations)."""

    def __init__(self, model: nn.Module, mean: np.ndarray, scale: float, uses_corr: bool,
                 backbone: nn.Module | None = None, image_mean=None, image_std=None, uses_anchors: bool = False):
        super().__init__()
        self.model = model
        self.uses_corr = uses_corr
        self.uses_anchors = uses_anchors
        self.backbone = backbone
        self.register_buffer("t_mean", torch.as_tensor(np.asarray(mean, np.float32)))
        self.register_buffer("t_scale", torch.tensor(float(scale), dtype=torch.float32))
        im = np.asarray(image_mean if image_mean is not None else (0.0, 0.0, 0.0), np.float32)
        isd = np.asarray(image_std if image_std is not None else (1.0, 1.0, 1.0), np.float32)
        self.register_buffer("image_mean", torch.as_tensor(im).reshape(1, 3, 1, 1))
        self.register_buffer("image_std", torch.as_tensor(isd).reshape(1, 3, 1, 1))

    def forward(self, x: torch.Tensor, node_mask: torch.Tensor, adj: torch.Tensor, edge_mask: torch.Tensor,
                rel_init: torch.Tensor, order: torch.Tensor, corr: torch.Tensor, corr_mask: torch.Tensor,
                anchor_index: torch.Tensor, anchor_geom: torch.Tensor
                ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        backbone = self.backbone
        if backbone is not None:
            B, N = x.shape[0], x.shape[1]
            images = (x.flatten(0, 1) / 255.0 - self.image_mean) / self.image_std
            pooled, _ = backbone(images)
            x = pooled.reshape(B, N, -1)
        batch = {"features": x, "node_mask": node_mask, "adj": adj, "edge_mask": edge_mask,
                 "rel_init": rel_init, "order": order}
        if self.uses_corr:
            batch["corr"] = corr
            batch["corr_mask"] = corr_mask
        if self.uses_anchors:
            batch["anchor_index"] = anchor_index
            batch["anchor_geom"] = anchor_geom
        out = self.model(batch)
        t = out["t"] * self.t_scale + self.t_mean
        t = t * node_mask.unsqueeze(-1).to(t.dtype)
        return out["q"], t, out["attention"]


def model_uses_corr(model: nn.Module) -> bool:
    """Whether the network reads ``corr``/``corr_mask`` (correspondence encoder present)."""
    return getattr(model, "corr_enc", None) is not None


def model_uses_anchors(model: nn.Module) -> bool:
    """Whether the network takes its anchors and their geometry as inputs (``model.anchor_geometry``)."""
    return bool(getattr(model, "anchor_geometry", False))


def input_names(uses_corr: bool, with_backbone: bool, uses_anchors: bool = False) -> List[str]:
    return (["images" if with_backbone else "features"] + GRAPH_INPUTS + (CORR_INPUTS if uses_corr else [])
            + (ANCHOR_INPUTS if uses_anchors else []))


def feed(inputs: List[torch.Tensor], net: "ExportedNetwork") -> List[torch.Tensor]:
    """The inputs of :func:`example_inputs` that the exported ``net`` takes, in its order."""
    full = dict(zip(["x"] + GRAPH_INPUTS + CORR_INPUTS + ANCHOR_INPUTS, inputs))
    names = ["x"] + GRAPH_INPUTS + (CORR_INPUTS if net.uses_corr else []) + (ANCHOR_INPUTS if net.uses_anchors else [])
    return [full[n] for n in names]


def example_inputs(B: int, N: int, feature_dim: int, kc: int = 8, seed: int = 0,
                   image_size: Tuple[int, int] | None = None, bank: int = 1, per_node: int = 1,
                   bank_pose: torch.Tensor | None = None) -> List[torch.Tensor]:
    """A deterministic random batch: symmetric random edges, last window padded by two nodes; each
    node's ``per_node`` anchors among ``bank`` training frames, with random two-view geometry.

    ``bank_pose [bank, 7]`` (the anchors' poses): each node's directions then point from its
    anchors to one random place near them, 0.3° apart, as real geometry does. Random directions
    have no common point, and the robust ray intersection (``model.anchor_ray_sigma_deg``) is
    chaotic on them, so that float rounding alone would tell the export from PyTorch."""
    g = torch.Generator().manual_seed(seed)
    sizes = [N] + [max(1, N - 2)] * (B - 1)
    node_mask = torch.zeros(B, N, dtype=torch.bool)
    for b, n in enumerate(sizes):
        node_mask[b, :n] = True
    pair = node_mask.unsqueeze(2) & node_mask.unsqueeze(1)
    upper = torch.rand(B, N, N, generator=g) < 0.6
    upper = torch.triu(upper, 1)
    edges = (upper | upper.transpose(1, 2)) & pair
    eye = torch.eye(N, dtype=torch.bool).unsqueeze(0) & pair
    edge_mask = edges | eye
    s = torch.rand(B, N, N, generator=g) * 0.9 + 0.05
    s = torch.triu(s, 1)
    adj = (s + s.transpose(1, 2)) * edges + eye.float()
    rel_init = torch.zeros(B, N, N, 7)
    rel_init[..., 0] = 1
    order = torch.arange(N).unsqueeze(0).expand(B, N).contiguous() * node_mask
    corr = torch.rand(B, N, N, kc, 4, generator=g) * 2 - 1
    corr_mask = (torch.rand(B, N, N, kc, generator=g) < 0.7) & edges.unsqueeze(-1)
    if image_size is not None:
        w, h = image_size
        x = torch.rand(B, N, 3, h, w, generator=g) * 255
    else:
        x = torch.randn(B, N, feature_dim, generator=g)
    anchor_index = torch.randint(0, max(1, bank), (B, N, per_node), generator=g)
    turn = 0.1 * torch.randn(B, N, per_node, 4, generator=g)
    q_rel = nn.functional.normalize(torch.tensor([1.0, 0, 0, 0]) + turn, dim=-1)
    direction = nn.functional.normalize(torch.randn(B, N, per_node, 3, generator=g), dim=-1)
    if bank_pose is not None and bank_pose.shape[0] == bank:
        centres = bank_pose[:, 4:].float()
        spot = centres.mean(0) + centres.std(0, unbiased=False) * torch.randn(B, N, 1, 3, generator=g)
        R = quat_to_matrix(bank_pose[anchor_index, :4].float())           # [B,N,k,3,3] camera-to-world
        towards = (R.transpose(-1, -2) @ (spot - centres[anchor_index]).unsqueeze(-1)).squeeze(-1)
        noise = torch.randn(B, N, per_node, 3, generator=g) * math.radians(0.3)
        direction = nn.functional.normalize(nn.functional.normalize(towards, dim=-1) + noise, dim=-1)
    anchor_geom = torch.cat((q_rel, direction, torch.rand(B, N, per_node, 1, generator=g)), -1)
    return [x, node_mask, adj, edge_mask, rel_init, order, corr, corr_mask, anchor_index, anchor_geom]


def build_exportable(run, with_backbone: bool = False) -> ExportedNetwork:
    """The :class:`ExportedNetwork` of a loaded run (``inference.Run``)."""
    if run.variant == "retrieval" or not isinstance(run.model, nn.Module):
        raise TransCampError(f"--run {run.run_dir}: variant {run.variant} has no network to export (it copies the "
                             "pose of the most similar training image); export a transcamp or posenet run")
    model = run.model.cpu().eval()
    tuned = getattr(model, "backbone", None)
    if tuned is not None and not with_backbone:
        raise TransCampError(f"--run {run.run_dir}: this run fine-tuned its backbone "
                             f"(backbone.freeze={run.config['backbone']['freeze']}), so features of the "
                             "ImageNet backbone would not match it: export with --with-backbone")
    backbone = image_mean = image_std = None
    if with_backbone:

        bb = run.config["backbone"]
        if tuned is not None:
            model = copy.copy(model)  # the wrapper runs the fine-tuned backbone itself, on every node
            model._modules = dict(model._modules, backbone=None)  # own module table: run.model keeps its backbone
            backbone = tuned
        else:
            backbone = build_backbone(bb["name"], str(bb["weights"]), "all").eval()
        norm = ImageNormalizer.for_backbone(bb["name"])
        image_mean, image_std = norm.mean, norm.std
    return ExportedNetwork(model, run.normalizer.mean, run.normalizer.scale, model_uses_corr(model), backbone,
                           image_mean, image_std, model_uses_anchors(model)).eval()


def _anchor_shape(run) -> dict:
    """Bank size and anchors per node (``model.anchor_votes``, or ``anchor_triangulate`` when more) of an
    anchored run (1 and 1 otherwise): what its anchor inputs index."""
    model = run.model
    if not getattr(model, "anchored", False):
        return {"bank": 1, "per_node": 1}
    return {"bank": int(model.anchor_feat.shape[0]), "per_node": int(model.anchors_per_node())}


def _corr_size(run) -> int:
    return int(run.config.get("graph", {}).get("corr_per_edge", 32))


def _metadata(run, net: ExportedNetwork, fmt: str, with_backbone: bool) -> dict:
    names = input_names(net.uses_corr, with_backbone, net.uses_anchors)
    anchors = {}
    if net.uses_anchors:  # what the caller must supply: anchors into the training split, matched two-view
        anchors = {"anchors": {**_anchor_shape(run), "geometry": "qw qx qy qz dx dy dz m of match(anchor, node)",
                               "training_frames": [f.name for f in run.training_frames()]}}
    return {**anchors, "run": str(run.run_dir), "variant": run.variant, "step": run.step, "format": fmt,
            "inputs": names, "outputs": OUTPUTS, "feature_dim": run.feature_dim,
            "corr_per_edge": _corr_size(run), "window": run.window_size,
            "backbone": run.config["backbone"]["name"] if with_backbone else None,
            "translation": "world units (normaliser folded in)",
            "normalizer": {"mean": [float(v) for v in run.normalizer.mean], "scale": float(run.normalizer.scale)}}


def _blocker(exc: BaseException) -> str:
    """The first line of an exporter error: the construct that blocked it."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def export_torchscript(net: ExportedNetwork, inputs: List[torch.Tensor], meta: dict) -> bytes:
    """Script the wrapper (dynamic shapes); fall back to tracing and say why (``meta["torchscript"]``:
    the method). Returns the file's bytes."""
    method = "script"
    warnings.filterwarnings("ignore", category=FutureWarning, module=r"torch\.jit")
    target = _exported_module(net)
    args = tuple(feed(inputs, net))
    try:
        module = torch.jit.script(target)
    except Exception as exc:  # noqa: BLE001 - any scripting failure falls back to tracing
        meta["script_blocker"] = _blocker(exc)
        warnings.warn(f"torch.jit.script failed ({meta['script_blocker']}); tracing instead "
                      "(shapes other than the traced ones may be wrong)", stacklevel=2)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            module = torch.jit.trace(target, args, check_trace=False)
        method = "trace"
    meta["torchscript"] = method
    buffer = io.BytesIO()
    torch.jit.save(module, buffer, _extra_files={"transcamp.json": json.dumps(meta)})
    return buffer.getvalue()


class _ExportableMHA(nn.Module):
    """Self-attention with the weights of an ``nn.MultiheadAttention``, written with shape-free reshapes.

    PyTorch's ``multi_head_attention_forward`` reshapes with ``bsz * num_heads`` computed in
    Python, so the legacy ONNX exporter freezes the batch and window size of the example input
    (pytorch/pytorch#120075, #122321); this module computes the same attention with ``unflatten``/
    ``flatten`` so that ``B`` and ``N`` stay dynamic. Only what ``nn.TransformerEncoderLayer`` calls
    is supported (self-attention, key padding mask, no attention mask, no weights returned).
    """

    def __init__(self, mha: nn.MultiheadAttention):
        super().__init__()
        self.embed_dim, self.num_heads, self.batch_first = mha.embed_dim, mha.num_heads, mha.batch_first
        self._qkv_same_embed_dim = mha._qkv_same_embed_dim
        self.in_proj_weight, self.in_proj_bias, self.out_proj = mha.in_proj_weight, mha.in_proj_bias, mha.out_proj

    def merge_masks(self, attn_mask, key_padding_mask, query):
        return nn.MultiheadAttention.merge_masks(self, attn_mask, key_padding_mask, query)

    def forward(self, query, key, value, key_padding_mask=None, need_weights=False, attn_mask=None,
                average_attn_weights=True, is_causal=False):
        if attn_mask is not None or need_weights:
            raise TransCampError("export: only self-attention with a key padding mask can be exported")
        qkv = nn.functional.linear(query, self.in_proj_weight, self.in_proj_bias)
        q, k, v = (x.unflatten(-1, (self.num_heads, -1)).transpose(1, 2) for x in qkv.chunk(3, -1))
        scores = q @ k.transpose(-1, -2) / (q.shape[-1] ** 0.5)
        if key_padding_mask is not None:
            kpm = key_padding_mask[:, None, None, :]
            scores = scores.masked_fill(kpm, float("-inf")) if kpm.dtype == torch.bool else scores + kpm
        out = (scores.softmax(-1) @ v).transpose(1, 2).flatten(2)
        return self.out_proj(out), None


def onnx_ready(net: ExportedNetwork) -> tuple[ExportedNetwork, int]:
    """A copy of ``net`` with batch-first ``nn.MultiheadAttention`` modules made shape-dynamic."""

    net = copy.deepcopy(net)
    swapped = 0
    for parent in list(net.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.MultiheadAttention) and child.batch_first and child._qkv_same_embed_dim:
                setattr(parent, name, _ExportableMHA(child))
                swapped += 1
    return net.eval(), swapped


def export_onnx(net: ExportedNetwork, inputs: List[torch.Tensor], meta: dict, opset: int = 17) -> bytes:
    """ONNX with dynamic ``B`` and ``N`` (TorchScript-based exporter; no onnxscript needed): the file's bytes."""
    names = meta["inputs"]
    args = tuple(feed(inputs, net))
    net, swapped = onnx_ready(net)
    if swapped:
        meta["onnx_rewrites_mha"] = f"{swapped} nn.MultiheadAttention module(s) exported with dynamic reshapes"
    wrapped = _exported_module(net)
    axes = {}
    for name in names:
        axes[name] = {0: "B", 1: "N"}
        if name in ("adj", "edge_mask", "rel_init", "corr", "corr_mask"):
            axes[name][2] = "N"
    for name in OUTPUTS:
        axes[name] = {0: "B", 1: "N"} | ({2: "N"} if name == "attention" else {})
    buffer = io.BytesIO()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(wrapped, args, buffer, input_names=names, output_names=OUTPUTS,
                              dynamic_axes=axes, opset_version=opset, dynamo=False, do_constant_folding=True)
    except Exception as exc:  # noqa: BLE001 - report the construct, as a user-facing error
        raise TransCampError(f"--format onnx: the model cannot be exported to ONNX: {_blocker(exc)}") from exc
    import onnx

    proto = onnx.load_model_from_string(buffer.getvalue())
    fixed = fix_bool_eyelike(proto)
    if fixed:
        meta["onnx_rewrites"] = (f"{fixed} bool EyeLike node(s) (torch.eye(..., dtype=torch.bool)) computed in "
                                 "float + Cast")
    entry = proto.metadata_props.add()
    entry.key, entry.value = "transcamp", json.dumps(meta)
    return proto.SerializeToString()


def fix_bool_eyelike(proto) -> int:
    """Rewrite bool ``EyeLike`` nodes as float ``EyeLike`` + ``Cast`` (onnxruntime has no bool kernel).

    ``torch.eye(N, dtype=torch.bool)`` in the model exports as ``EyeLike`` on a bool tensor, which
    onnxruntime rejects (NOT_IMPLEMENTED). Returns the number of nodes rewritten.
    """
    import onnx
    from onnx import TensorProto, helper

    inferred = onnx.shape_inference.infer_shapes(proto)
    types = {v.name: v.type.tensor_type.elem_type
             for v in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)}
    nodes, count = [], 0
    for node in proto.graph.node:
        dtype = next((a.i for a in node.attribute if a.name == "dtype"), None)
        out_type = dtype if dtype is not None else types.get(node.input[0]) if node.input else None
        if node.op_type != "EyeLike" or out_type != TensorProto.BOOL:
            nodes.append(node)
            continue
        count += 1
        src = node.input[0]
        as_float = helper.make_node("Cast", [src], [f"{src}__float{count}"], to=TensorProto.FLOAT)
        eye = helper.make_node("EyeLike", [as_float.output[0]], [f"{node.output[0]}__float"],
                               name=f"{node.name}__float", dtype=TensorProto.FLOAT,
                               **{a.name: a.i for a in node.attribute if a.name == "k"})
        back = helper.make_node("Cast", [eye.output[0]], [node.output[0]], to=TensorProto.BOOL)
        nodes += [as_float, eye, back]
    if count:
        del proto.graph.node[:]
        proto.graph.node.extend(nodes)
    return count


class _WithoutCorr(nn.Module):
    """The wrapper without the ``corr`` and anchor inputs, for models that read neither."""

    def __init__(self, net: ExportedNetwork):
        super().__init__()
        self.net = net

    def forward(self, x, node_mask, adj, edge_mask, rel_init, order):
        return self.net(x, node_mask, adj, edge_mask, rel_init, order, torch.zeros(0),
                        torch.zeros(0, dtype=torch.bool), torch.zeros(0, dtype=torch.long), torch.zeros(0))


class _WithoutAnchors(nn.Module):
    """The wrapper without the anchor inputs (a model that reads correspondences, not anchors)."""

    def __init__(self, net: ExportedNetwork):
        super().__init__()
        self.net = net

    def forward(self, x, node_mask, adj, edge_mask, rel_init, order, corr, corr_mask):
        return self.net(x, node_mask, adj, edge_mask, rel_init, order, corr, corr_mask,
                        torch.zeros(0, dtype=torch.long), torch.zeros(0))


class _AnchorsWithoutCorr(nn.Module):
    """The wrapper without the ``corr`` inputs, for a model that reads its anchors."""

    def __init__(self, net: ExportedNetwork):
        super().__init__()
        self.net = net

    def forward(self, x, node_mask, adj, edge_mask, rel_init, order, anchor_index, anchor_geom):
        return self.net(x, node_mask, adj, edge_mask, rel_init, order, torch.zeros(0),
                        torch.zeros(0, dtype=torch.bool), anchor_index, anchor_geom)


def _exported_module(net: ExportedNetwork) -> nn.Module:
    """``net`` with exactly the inputs it reads (:func:`input_names`)."""
    if net.uses_corr:
        return net if net.uses_anchors else _WithoutAnchors(net)
    return _AnchorsWithoutCorr(net) if net.uses_anchors else _WithoutCorr(net)


def is_export(path: Path) -> bool:
    """Whether ``path`` is a file ``transcamp export`` wrote (TorchScript or ONNX with its ``transcamp`` record)."""
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            return any(n.endswith("extra/transcamp.json") for n in archive.namelist())
    import onnx

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception:  # noqa: BLE001 - whatever a file of another kind makes protobuf raise
        return False
    return any(entry.key == "transcamp" for entry in proto.metadata_props)


EXPORT_FILE = OutputKind("a transcamp export", accepts=is_export)


def check_export_out(out: str | Path, fmt: str, run_dir: str | Path, force: bool = False) -> Path:
    """``--out`` of an export, before any work: named for its format, never one of the run's files, and
    (without ``force``) a new file or an export (:func:`transcamp.io.check_output`)."""
    if fmt not in FORMATS:
        raise TransCampError(f"--format {fmt!r}: choose {' or '.join(FORMATS)}")
    folder = run_folder(run_dir, "--run")
    out = check_output(out, "--out", EXPORT_FILE, [Path(run_dir), *(folder / n for n in RUN_FILES)], force)
    if (out.suffix == ".onnx") != (fmt == "onnx"):
        want = "a name ending .onnx" if fmt == "onnx" else "a name not ending .onnx, e.g. model.pt"
        raise TransCampError(f"--out {out}: --format {fmt} needs {want} (readers tell the format by the suffix)")
    return out


def load_exported(path: str | Path, fmt: str | None = None):
    """A callable ``f(*inputs) -> (q, t, attention)`` as numpy, for a TorchScript or ONNX file
    (``fmt``; default: ONNX for a ``.onnx`` file)."""
    path = Path(path)
    if (fmt or ("onnx" if path.suffix == ".onnx" else "torchscript")) == "onnx":
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]

        def run_onnx(*inputs):
            feed = {n: x.numpy() if isinstance(x, torch.Tensor) else x for n, x in zip(names, inputs)}
            return tuple(session.run(OUTPUTS, feed))

        return run_onnx
    module = torch.jit.load(str(path), map_location="cpu")
    module.eval()

    def run_ts(*inputs):
        with torch.no_grad():
            return tuple(o.numpy() for o in module(*inputs))

    return run_ts


def reference_outputs(net: ExportedNetwork, inputs: List[torch.Tensor]) -> tuple:
    with torch.no_grad():
        return tuple(o.numpy() for o in net(*inputs))


def verify(net: ExportedNetwork, path: Path, meta: dict, shapes: List[Tuple[int, int]],
           image_size: Tuple[int, int] | None = None) -> float:
    """Largest |exported - PyTorch| over ``q`` and ``t`` on random batches of the given ``(B, N)``."""
    fn = load_exported(path, meta["format"])
    worst = 0.0
    for k, (B, N) in enumerate(shapes):
        bank_pose = getattr(net.model, "anchor_pose", None) if net.uses_anchors else None
        inputs = example_inputs(B, N, meta["feature_dim"], meta["corr_per_edge"], seed=k + 1, image_size=image_size,
                                bank_pose=bank_pose,
                                **{k_: v for k_, v in meta.get("anchors", {}).items() if k_ in ("bank", "per_node")})
        ref = reference_outputs(net, inputs)
        got = fn(*feed(inputs, net))
        for r, g_ in zip(ref[:2], got[:2]):
            if r.shape != g_.shape:
                raise TransCampError(f"{path}: exported output shape {g_.shape} differs from PyTorch {r.shape} "
                                     f"at B={B}, N={N}")
            worst = max(worst, float(np.abs(r - g_).max()))
    return worst


def export_run(run_dir: str | Path, fmt: str, out: str | Path, with_backbone: bool = False, check: bool = True,
               image_size: Tuple[int, int] = (341, 256), opset: int = 17, force: bool = False) -> dict:
    """Export a run; returns the metadata (plus ``max_abs_diff`` when checked). ``force``: replace an
    ``out`` that is not an export (:func:`check_export_out`)."""

    out = check_export_out(out, fmt, run_dir, force)
    return export_loaded(load_run(run_dir, "cpu"), fmt, out, with_backbone, check, image_size, opset)


def cache_network(run, path: Path | None = None) -> Path:
    """Write the ONNX export of a loaded run (on the CPU) where ``exported.network_path`` looks for
    it, checked against PyTorch, with the anchor bank of a network that matches its anchors and
    the sidecar of their digests (``exported.write_network``), in the private cache folder. It is
    exported to a temporary name first (``model.runtime.part_path``: a killed export's file is
    removed by a later one). ``path``: that place as computed before the run was loaded; where
    the run's files changed since (a run still training), nothing is cached, so that no export is
    kept under another checkpoint's key."""
    path = network_path(run.run_dir) if path is None else Path(path)
    part = part_path(cache_folder(path.parent) / path.name)
    try:
        export_loaded(run, "onnx", part)
        if network_path(run.run_dir) != path:
            raise TransCampError(f"{run.run_dir}: the run's files changed while it was exported; not cached")
        bank = run.model.anchor_feat.detach().cpu().numpy() if model_uses_anchors(run.model) else None
        write_network(path, part.read_bytes(), bank)
    finally:
        part.unlink(missing_ok=True)
    return path


def export_loaded(run, fmt: str, out: str | Path, with_backbone: bool = False, check: bool = True,
                  image_size: Tuple[int, int] = (341, 256), opset: int = 17) -> dict:
    """:func:`export_run` of a run already loaded (``runs.load_run``) on the CPU, to an unchecked ``out``
    (written and verified under a temporary name, then renamed: ``transcamp.io.atomic_path``)."""
    net = build_exportable(run, with_backbone)
    meta = _metadata(run, net, fmt, with_backbone)
    size = image_size if with_backbone else None
    N = max(2, run.window_size)
    bank_pose = run.model.anchor_pose.detach().cpu() if getattr(run.model, "anchored", False) else None
    inputs = example_inputs(2, N, run.feature_dim, _corr_size(run), seed=0, image_size=size, bank_pose=bank_pose,
                            **_anchor_shape(run))
    data = export_torchscript(net, inputs, meta) if fmt == "torchscript" else export_onnx(net, inputs, meta, opset)
    with atomic_path(out) as part:
        part.write_bytes(data)
        if check:
            shapes = [(2, N), (1, N + 3)] if not with_backbone else [(1, N)]
            meta["max_abs_diff"] = verify(net, part, meta, shapes, size)
            meta["check_shapes"] = shapes
            if meta["max_abs_diff"] > ATOL:
                raise TransCampError(f"{out}: exported model differs from PyTorch by {meta['max_abs_diff']:.2e} "
                                     f"(> {ATOL:g}); nothing written")
    return meta


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, type=Path, help="run directory written by `transcamp train`")
    parser.add_argument("--format", required=True, choices=FORMATS)
    parser.add_argument("--out", required=True, type=Path, help="file to write (.pt / .onnx)")
    parser.add_argument("--with-backbone", action="store_true",
                        help="include the backbone: input images [B,N,3,H,W] RGB 0..255 instead of features")
    parser.add_argument("--image-size", default="341x256", help="WxH of the check images with --with-backbone")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    parser.add_argument("--no-verify", action="store_true", help="skip the comparison with the PyTorch model")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out that is not an export (never one of the run's files)")


def run(args: argparse.Namespace) -> int:
    meta = export_run(args.run, args.format, args.out, args.with_backbone, not args.no_verify,
                      parse_size(args.image_size, "--image-size"), args.opset, args.force)
    how = f" ({meta['torchscript']})" if "torchscript" in meta else ""
    print(f"transcamp export: {meta['variant']} -> {args.out} [{args.format}{how}]; "
          f"inputs {', '.join(meta['inputs'])}; outputs {', '.join(OUTPUTS)}")
    for key in ("onnx_rewrites", "onnx_rewrites_mha"):
        if key in meta:
            print(f"  rewritten for ONNX: {meta[key]}")
    if "script_blocker" in meta:
        print(f"  torch.jit.script was blocked by: {meta['script_blocker']}")
    if "max_abs_diff" in meta:
        print(f"  check against PyTorch at (B, N) = {meta['check_shapes']}: max |diff| {meta['max_abs_diff']:.2e} "
              f"(tolerance {ATOL:g})")
    return 0
