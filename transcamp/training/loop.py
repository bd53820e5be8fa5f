"""`transcamp train`: train any variant from a YAML config, resumable, single process or DDP.

Pipeline: load dataset(s) -> PoseNormalizer fitted on the training split -> frozen-backbone
embeddings (cached) -> view-graph cache for the train and test splits -> random training windows
-> model -> GraphLoss -> optimizer (SGD by default, learning rate annealed geometrically from
``optim.lr_start`` to ``optim.lr_end`` over ``train.steps``, as in the paper). With
``backbone.freeze`` partial or none the windows carry images instead of cached features and the
backbone trains with the rest (:func:`fine_tunes`).

A run directory holds ``config.yaml`` (resolved), ``normalizer.json``, ``checkpoint.pt`` (atomic;
everything needed to continue exactly: weights, optimizer, scheduler, step, RNG states, window
sampler), ``metrics.jsonl`` / ``metrics.csv`` and TensorBoard events when tensorboard is installed.
While a process trains in a run folder it holds the folder's lock (``io.folder_lock``): a second
``train`` into it is refused. Without ``--resume`` the folder must be new, empty, or a run of the
same config that saved no checkpoint; ``--force`` replaces another run (:func:`claim_run_dir`).
Under ``torchrun`` (RANK/WORLD_SIZE set) the model is wrapped in DistributedDataParallel, windows
are sharded by rank and only rank 0 writes files.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from contextlib import ExitStack, contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from transcamp.anchors import attach_anchors, query_anchors
from transcamp.config import CONFIG_DIR, cache_root, load_config, needs_graph
from transcamp.config_keys import VARIANTS
from transcamp.data import Part, load_parts
from transcamp.errors import TransCampError
from transcamp.hardware import resolve_device
from transcamp.io import OutputKind, check_output, files_of, folder_lock, foreign_entries
from transcamp.loss import describe_terms, nonfinite_terms
from transcamp.metrics import pose_errors
from transcamp.model.build import build_network, check_model_section, model_config
from transcamp.model.retrieval import RetrievalLocalizer
from transcamp.predict import predict_frames
from transcamp.runs import load_checkpoint, read_weights_file, save_checkpoint, write_run_files
from transcamp.training.distributed import Dist, init_distributed
from transcamp.training.ema import WeightAverage
from transcamp.training.loader import loader_workers, training_batches
from transcamp.training.logs import MetricsLog
from transcamp.training.optim import build_loss, build_optimizer, build_scheduler, param_groups
from transcamp.training.sampler import WindowSampler
from transcamp.training.state import rng_state, seed_everything, set_rng_state


def evaluate_parts(model, parts: list[Part], cfg: dict, device) -> dict:
    """Median / mean errors on the evaluation split of every part (world units).

    With ``data.holdout_every`` that split holds out training frames and the figures are
    ``val_*``; otherwise it is the test split, and the figures are ``test_*``: for watching a run
    only, never for choosing settings (choose on a holdout, as ``bench accuracy --validation``).
    """
    prefix = "val" if parts and all(p.validation for p in parts) else "test"
    out: dict[str, float] = {}
    te_all, re_all = [], []
    for part in parts:
        if not part.test:
            continue
        anchors = query_anchors(model, part.test, part.test_feats, part.train, cache_root(cfg), cfg["graph"])
        q, t, _ = predict_frames(model, part.test, part.graph, part.test_feats, part.normalizer,
                                 window_size=int(cfg["graph"]["window"]), skip=int(cfg["graph"]["skip"]),
                                 device=device, batch_windows=int(cfg["train"]["batch"]),
                                 unordered=bool(cfg["graph"]["unordered"]), images=part.images, anchors=anchors)
        te, re = pose_errors(q, t, np.stack([f.q for f in part.test]), np.stack([f.t for f in part.test]))
        te_all.append(te)
        re_all.append(re)
        if len(parts) > 1:
            out[f"{prefix}_{part.label}_median_translation_error"] = float(np.median(te))
            out[f"{prefix}_{part.label}_median_rotation_error_deg"] = float(np.median(re))
    if not te_all:
        return out
    te, re = np.concatenate(te_all), np.concatenate(re_all)
    out.update({f"{prefix}_median_translation_error": float(np.median(te)),
                f"{prefix}_median_rotation_error_deg": float(np.median(re)),
                f"{prefix}_mean_translation_error": float(te.mean()),
                f"{prefix}_mean_rotation_error_deg": float(re.mean())})
    return out


@dataclass
class TrainResult:
    """What :func:`train` returns: the run folder, the steps done and the last validation."""

    run_dir: Path
    step: int
    metrics: dict = field(default_factory=dict)
    model: Any = None
    seconds: float = 0.0
    stopped_early: bool = False


class _StopFlag:
    """SIGINT sets ``requested``; training checkpoints at the end of the step, then stops."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.getsignal(signal.SIGINT)

            def handler(signum, frame):
                if self.requested:
                    raise KeyboardInterrupt
                self.requested = True

            signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


RUN_FOLDER = OutputKind("a run", folder=True,
                       names=("config.yaml", "normalizer.json", "checkpoint.pt", "metrics.jsonl", "metrics.csv"))


def _check_run_contents(run_dir: Path, cfg: dict, force: bool) -> None:
    """A new run may start in ``run_dir`` (locked): empty, or a run of ``cfg`` itself that saved no
    checkpoint (a restart loses nothing), or any run with ``force``, whose files are then removed."""
    entries = foreign_entries(run_dir)
    if not entries:
        return
    if force:
        for name in RUN_FOLDER.names:
            (run_dir / name).unlink(missing_ok=True)
        for events in (run_dir / "tensorboard").glob("events.out.tfevents.*"):
            events.unlink()
        return
    if "checkpoint.pt" in entries:
        raise TransCampError(f"--out {run_dir} already holds a run (checkpoint.pt): pass --resume to continue it, "
                             "--force to replace it, or choose another --out")
    if "config.yaml" in entries or "metrics.jsonl" in entries:
        try:
            same = yaml.safe_load((run_dir / "config.yaml").read_text(encoding="utf-8")) == cfg
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            same = False
        if same:
            return
        raise TransCampError(f"--out {run_dir} holds another run (its config.yaml or metrics.jsonl, no checkpoint.pt "
                             "yet): choose another --out, or pass --force to replace it")
    more = f" and {len(entries) - 1} more" if len(entries) > 1 else ""
    raise TransCampError(f"--out {run_dir}: the folder holds {entries[0]!r}{more}, not a run; choose a new or empty "
                         "folder, or pass --force to train into it")


@contextmanager
def claim_run_dir(run_dir: Path, cfg: dict, resume: bool, force: bool, inputs: Iterable, dist_info: Dist,
                  device) -> Iterator[None]:
    """The run folder for the block to train in, checked by rank 0 and held under its lock
    (``io.folder_lock``) until the block ends; every rank raises when rank 0 refuses it.

    Refused: a file; a folder whose run files would replace one of ``inputs`` (without ``resume``:
    the ``--config`` file, the ``--init-from`` checkpoint); ``resume`` without a checkpoint; a
    folder another process trains in; and without ``resume``, what :func:`_check_run_contents` refuses.
    """
    refusal = None
    with ExitStack() as stack:
        if dist_info.main:
            try:
                check_output(run_dir, "--out", RUN_FOLDER, () if resume else inputs, force=True)
                if resume and not (run_dir / "checkpoint.pt").is_file():
                    raise TransCampError(f"--resume: {run_dir / 'checkpoint.pt'} does not exist (nothing to resume)")
                stack.enter_context(folder_lock(run_dir, "--out"))
                if not resume:
                    _check_run_contents(run_dir, cfg, force)
            except TransCampError as exc:
                refusal = exc
        if dist_info.enabled:
            flag = torch.tensor([0.0 if refusal is None else 1.0], device=device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            if refusal is None and flag.item():
                refusal = TransCampError(f"--out {run_dir}: refused on rank 0 (its message says why)")
        if refusal is not None:
            raise refusal
        yield


def train(cfg: dict, run_dir: str | Path, resume: bool = False, init_from: str | Path | None = None,
          max_steps: int | None = None, progress: bool = True, force: bool = False,
          inputs: Iterable = ()) -> TrainResult:
    """Train (or resume) the run ``run_dir`` with the resolved config ``cfg``, holding the folder
    (:func:`claim_run_dir`; ``force``: replace another run there; ``inputs``: files the run must not
    replace, such as its ``--config`` file)."""
    run_dir = Path(run_dir)
    check_model_section(cfg)
    if cfg["train"]["threads"]:
        torch.set_num_threads(int(cfg["train"]["threads"]))
    dist_info = init_distributed("cuda" if str(cfg["train"]["device"]).startswith("cuda") or (
        cfg["train"]["device"] == "auto" and torch.cuda.is_available()) else "cpu")
    device = resolve_device(str(cfg["train"]["device"]), dist_info.local_rank if dist_info.enabled else None)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    with claim_run_dir(run_dir, cfg, resume, force, files_of(init_from, *inputs), dist_info, device):
        return _train(cfg, run_dir, resume, init_from, max_steps, progress, dist_info, device)


def _train(cfg: dict, run_dir: Path, resume: bool, init_from, max_steps: int | None, progress: bool,
           dist_info: Dist, device) -> TrainResult:
    """:func:`train` in the folder it holds."""
    ckpt = load_checkpoint(run_dir / "checkpoint.pt", "--resume") if resume else None
    variant = cfg["model"]["variant"]
    seed = int(cfg["train"]["seed"])
    mc = model_config(cfg)
    caches = cache_root(cfg)
    show = progress and dist_info.main

    # caches: rank 0 computes, the others read them afterwards
    if dist_info.main:
        parts = load_parts(cfg, caches, device, show, needs_graph(variant))
    dist_info.barrier()
    if not dist_info.main:
        parts = load_parts(cfg, caches, device, False, needs_graph(variant))
    feature_dim = int(parts[0].train_feats.shape[-1])

    if dist_info.main:
        write_run_files(run_dir, cfg, parts[0].normalizer)

    if variant == "retrieval":
        return _store_retrieval(cfg, parts, run_dir, device, dist_info)

    seed_everything(seed)
    model = build_network(variant, mc, feature_dim, cfg["backbone"]).to(device)
    if init_from is not None and ckpt is None:
        _init_weights(model, Path(init_from), variant)
    if dist_info.main:  # anchors' pairs: rank 0 matches them first, as it prepares the caches
        attach_anchors(model, parts, cfg["train"], caches, cfg["graph"], show)
    dist_info.barrier()
    if not dist_info.main:
        attach_anchors(model, parts, cfg["train"], caches, cfg["graph"], False)
    loss_fn = build_loss(cfg["loss"])
    optimizer = build_optimizer(param_groups(model, float(cfg["backbone"]["lr_scale"]),
                                             float(cfg["optim"]["ray_lr_scale"])), cfg["optim"])
    scheduler = build_scheduler(optimizer, cfg)
    amp = bool(cfg["train"]["amp"]) and (device.type == "cuda" or bool(cfg["train"]["amp_cpu"]))
    if cfg["train"]["amp"] and not amp and show:
        print(f"transcamp train: train.amp applies on CUDA only; on {device.type} the run trains in float32 "
              "(train.amp_cpu=true autocasts there too, measured up to 10x slower)", file=sys.stderr)
    amp_dtype = torch.bfloat16 if cfg["train"]["amp_dtype"] == "bfloat16" else torch.float16
    if amp and device.type != "cuda" and amp_dtype != torch.bfloat16:
        raise TransCampError("train.amp on the CPU needs train.amp_dtype=bfloat16 (float16 autocast is CUDA only)")
    scaler = torch.amp.GradScaler("cuda", enabled=amp and device.type == "cuda" and amp_dtype == torch.float16)
    sampler = WindowSampler(parts, cfg["graph"]["window"], cfg["graph"]["skip"], cfg["train"]["batch"], seed,
                            cfg["train"]["windows_per_epoch"], dist_info.rank, dist_info.world,
                            unordered=bool(cfg["graph"]["unordered"]),
                            reverse=float(cfg["train"]["reverse_windows"]))
    ema = WeightAverage(model, float(cfg["train"]["ema"])) if cfg["train"]["ema"] else None
    step = 0
    if ckpt is not None:
        if ckpt.get("variant") != variant:
            raise TransCampError(f"--resume: the checkpoint is a {ckpt.get('variant')} run, the config says {variant}")
        model.load_state_dict(ckpt.get("model_raw", ckpt["model"]))
        if ema is not None:
            ema.load_state_dict({"updates": ckpt.get("ema_updates", 0), "shadow": ckpt["model"]})
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        if ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        sampler.load_state_dict(ckpt["sampler"])
        set_rng_state(ckpt["rng"])
        step = int(ckpt["step"])

    net = model
    if dist_info.enabled:
        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                      find_unused_parameters=True)

    steps = int(cfg["train"]["steps"])
    stop_at = min(steps, int(max_steps)) if max_steps is not None else steps
    log = MetricsLog(run_dir, dist_info.main, resume_step=step if ckpt is not None else None)

    def checkpoint() -> None:
        if not dist_info.main:
            return
        weights = {"model": model.state_dict()} if ema is None else {
            "model": ema.shadow, "model_raw": model.state_dict(), "ema_updates": ema.updates}
        save_checkpoint(run_dir / "checkpoint.pt", {
            "variant": variant, **weights, "model_config": mc,
            "feature_dim": feature_dim, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict() if scaler.is_enabled() else None, "step": step,
            "sampler": trained_state, "rng": rng_state(), "config": cfg,
            "normalizers": [p.normalizer.to_dict() for p in parts], "labels": [p.label for p in parts]})
        log.flush()

    last_eval: dict = {}
    trained_state = sampler.state_dict()  # the sampler after the last batch trained on (batches are built ahead)
    batches = training_batches(parts, sampler, loader_workers(cfg, any(p.images is not None for p in parts)))
    start = time.perf_counter()
    bar = tqdm(total=stop_at, initial=step, desc=f"train {variant}", unit="step", disable=not show)
    model.train()
    stopped = False
    with _StopFlag() as stop:
        while step < stop_at:
            batch, names, trained_state = next(batches)
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            ctx = torch.autocast(device.type, dtype=amp_dtype) if amp else nullcontext()
            with ctx:
                out = net(batch)
                total, terms = loss_fn(out, batch)
            _check_finite(total, terms, step + 1, names, dist_info, device)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(total).backward()
            if cfg["optim"]["grad_clip"]:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(model.parameters(), float(cfg["optim"]["grad_clip"]))
            lr = optimizer.param_groups[0]["lr"]
            scaler.step(optimizer)
            scaler.update()
            scheduler.step()
            if ema is not None:
                ema.update(model)
            step += 1
            bar.update()
            if step % int(cfg["train"]["log_every"]) == 0 or step == stop_at:
                row = {"step": step, "epoch": trained_state["epoch"], "lr": lr, "loss": float(total.detach()),
                       **{k: float(v.detach()) for k, v in terms.items()},
                       "seconds": time.perf_counter() - start}
                log.add(row)
                bar.set_postfix(loss=f"{row['loss']:.4f}", lr=f"{lr:.2e}")
            if dist_info.main and (step % int(cfg["train"]["eval_every"]) == 0 or step == steps):
                with ema.applied(model) if ema is not None else nullcontext():
                    last_eval = evaluate_parts(model, parts, cfg, device)
                if last_eval:
                    log.add({"step": step, **last_eval})
                model.train()
            if step % int(cfg["train"]["checkpoint_every"]) == 0:
                checkpoint()
            if stop.requested:
                stopped = True
                break
    bar.close()
    batches.close()
    checkpoint()
    log.close()
    if ema is not None:
        model.load_state_dict(ema.shadow)  # what the checkpoint's "model" holds
    seconds = time.perf_counter() - start
    if stopped:
        if dist_info.main:
            print(f"transcamp train: interrupted at step {step}; resume with --resume --out {run_dir}")
        raise KeyboardInterrupt
    return TrainResult(run_dir, step, last_eval, model, seconds, stopped_early=step < steps)


def _check_finite(total, terms: dict, step: int, names: list[list[str]], dist_info: Dist, device) -> None:
    """Stop with a TransCampError naming the step and the windows when the loss is NaN/inf."""
    bad = nonfinite_terms(total, terms)
    flag = torch.tensor([1.0 if bad else 0.0], device=device)
    if dist_info.enabled:
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    if flag.item() == 0:
        return
    if not bad:
        raise TransCampError(f"non-finite loss at step {step} on another rank: training stopped")
    values = describe_terms(total, terms, bad)
    windows = "; ".join("[" + ", ".join(w) + "]" for w in names)
    raise TransCampError(f"non-finite loss at step {step} ({values}); the batch's windows: {windows}. "
                         "The last checkpoint is intact; lower optim.lr_start or check these frames' poses.")


def _init_weights(model, path: Path, variant: str) -> None:
    """``--init-from``: copy matching weights (not optimiser state) from another run's checkpoint."""
    if path.is_dir():
        path = path / "checkpoint.pt"
    ckpt = read_weights_file(path, "--init-from")
    state = ckpt.get("model") if "model" in ckpt else ckpt
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise TransCampError(f"--init-from {path}: no model weights in this file")
    state = {k: v for k, v in state.items() if not k.startswith("anchor_")}  # the bank is this run's own
    own = model.state_dict()
    mismatched = [k for k, v in state.items() if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if mismatched:
        raise TransCampError(f"--init-from {path}: weights do not fit this model (e.g. {mismatched[0]} "
                             f"{tuple(state[mismatched[0]].shape)} vs {tuple(own[mismatched[0]].shape)}); "
                             "use the same model section and backbone")
    result = model.load_state_dict(state, strict=False)
    if not set(own) - set(result.missing_keys):
        raise TransCampError(f"--init-from {path}: no weight of the checkpoint matches a {variant} model")


def _store_retrieval(cfg: dict, parts: list[Part], run_dir: Path, device, dist_info: Dist) -> TrainResult:
    """The retrieval baseline: store training descriptors and world-unit poses, then validate."""
    model = RetrievalLocalizer(torch.cat([p.train_feats[0] for p in parts]),
                               np.concatenate([np.stack([f.q for f in p.train]) for p in parts]),
                               np.concatenate([np.stack([f.t for f in p.train]) for p in parts]))
    metrics = evaluate_parts(model, parts, cfg, device)
    if dist_info.main:
        save_checkpoint(run_dir / "checkpoint.pt", {
            "variant": "retrieval", "retrieval": model.state(), "model_config": {},
            "feature_dim": int(model.descriptors.shape[1]), "step": 0, "config": cfg,
            "normalizers": [p.normalizer.to_dict() for p in parts], "labels": [p.label for p in parts]})
        log = MetricsLog(run_dir, True)
        if metrics:
            log.add({"step": 0, **metrics})
        log.close()
    return TrainResult(run_dir, 0, metrics, model)


def configure_parser(parser) -> None:
    parser.add_argument("--config", help="YAML config: a path or a packaged name (synth, 7scenes, cambridge, "
                                         "robotcar, fox, kitti); optional with --resume")
    parser.add_argument("--out", help="run folder (default: runs/<config name>-<variant>)")
    parser.add_argument("--variant", choices=VARIANTS, help="model variant (sets model.variant)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set train.steps=500 (repeatable)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument("--force", action="store_true",
                        help="start afresh in an --out that holds another run (its files are removed) or other files")
    parser.add_argument("--init-from", metavar="CKPT", help="start from these weights (a checkpoint.pt or run "
                                                            "folder), e.g. a pretrained run; optimiser restarts")
    parser.add_argument("--seed", type=int, help="random seed (sets train.seed)")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (sets train.device)")
    parser.add_argument("--max-steps", type=int, metavar="N",
                        help="stop after step N (checkpointed; the schedule still spans train.steps)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def resolve_args(args) -> tuple[dict, Path]:
    """The resolved config and run folder of the command-line arguments."""
    overrides = list(args.overrides)
    if args.variant:
        overrides.append(f"model.variant={args.variant}")
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    if args.device:
        overrides.append(f"train.device={args.device}")
    if args.resume:
        if not args.out:
            raise TransCampError("--resume needs --out RUN_DIR (the run to continue)")
        saved = Path(args.out) / "config.yaml"
        if not saved.is_file():
            raise TransCampError(f"--resume: {saved} does not exist (nothing to resume)")
        if args.config:
            print("transcamp train: --resume uses the run's own config.yaml; --config is ignored")
        return load_config(saved, overrides), Path(args.out)
    if not args.config:
        raise TransCampError("--config is required (a YAML path or one of: "
                             + ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))) + ")")
    cfg = load_config(args.config, overrides)
    out = Path(args.out) if args.out else Path("runs") / f"{Path(args.config).stem}-{cfg['model']['variant']}"
    return cfg, out


def run(args) -> int:
    if args.max_steps is not None and args.max_steps < 1:
        raise TransCampError(f"--max-steps must be positive, got {args.max_steps}")
    cfg, out = resolve_args(args)
    result = train(cfg, out, resume=args.resume, init_from=args.init_from, max_steps=args.max_steps,
                   progress=not args.no_progress, force=args.force, inputs=[args.config] if args.config else [])
    if int(os.environ.get("RANK", "0")) == 0:
        summary = {"run": str(result.run_dir), "step": result.step, "seconds": round(result.seconds, 2),
                   **result.metrics}
        print(json.dumps(summary))
    return 0

