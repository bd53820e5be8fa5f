"""The prepared GPU check (`make gpu-check`): everything this project can only measure on a GPU,
in under 5 minutes, written to one JSON.

1. the CUDA tests (``pytest -m cuda tests/test_cuda.py``);
2. 200 mixed-precision (bfloat16) training steps of TransCamP with a fine-tuned backbone
   (``backbone.freeze=partial``) on a small rendered synthetic scene;
3. ``transcamp bench speed --device cuda`` at N = 8, 16, 32 (the project's target: 200 frames/s
   end to end at N = 8 on one H100).

Usage: ``python scripts/gpu_check.py --out gpu_check.json`` (in the repository root, with the
package and its test extras installed). Each part records its own error instead of stopping the
others; the exit status is 0 only when every part passed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def part(result: dict, name: str, fn) -> None:
    print(f"[gpu-check] {name} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        result[name] = {"ok": True, **fn()}
    except Exception as exc:  # noqa: BLE001 - recorded; the other parts still run
        result[name] = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
    result[name]["seconds"] = time.perf_counter() - t0


def cuda_tests() -> dict:
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "cuda", "tests/test_cuda.py", "-p",
                           "no:cacheprovider"], cwd=ROOT, capture_output=True, text=True, timeout=240)
    tail = done.stdout.strip().splitlines()[-1:] or [""]
    if done.returncode != 0:
        raise RuntimeError(f"pytest exit {done.returncode}: {done.stdout[-3000:]}{done.stderr[-2000:]}")
    return {"summary": tail[0]}


def amp_training(work: Path) -> dict:
    from transcamp.config import load_config
    from transcamp.synth import synthesize
    from transcamp.training.loop import train

    scene = synthesize(work / "scene", seed=0, num_sequences=3, frames_per_sequence=60, test_sequences=1)
    steps = 200
    cfg = load_config("synth", [f"data.root={scene}", f"cache.dir={work / 'cache'}", "train.device=cuda",
                                "train.amp=true", "train.amp_dtype=bfloat16", "backbone.freeze=partial",
                                "backbone.augment_copies=0", f"train.steps={steps}", f"train.eval_every={steps}",
                                f"train.checkpoint_every={steps}", "train.log_every=50"])
    t0 = time.perf_counter()
    res = train(cfg, work / "run", progress=False)
    seconds = time.perf_counter() - t0
    import torch

    return {"steps": int(res.step), "train_seconds": seconds, "steps_per_second": steps / seconds,
            "peak_gpu_memory_mb": torch.cuda.max_memory_allocated() / 2**20,
            "final_metrics": getattr(res, "metrics", None)}


def speed(work: Path) -> dict:
    out = work / "speed.json"
    done = subprocess.run([sys.executable, "-m", "transcamp", "bench", "speed", "--device", "cuda", "--windows",
                           "8,16,32", "--repeats", "5", "--localize-frames", "0", "--refine-capture", "none",
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=240)
    if done.returncode != 0:
        raise RuntimeError(f"bench speed exit {done.returncode}: {done.stderr[-3000:]}")
    data = json.loads(out.read_text())
    e2e = {n: row["end_to_end"]["fps"] for n, row in data["windows"].items()}
    fps8 = e2e.get("8")
    return {"end_to_end_fps": e2e, "target_fps_at_8": 200.0, "met": bool(fps8 is not None and fps8 >= 200.0),
            "bench_speed": data}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("gpu_check.json"), help="JSON file to write")
    args = parser.parse_args(argv)
    import torch

    result: dict = {"torch": torch.__version__, "cuda_available": torch.cuda.is_available()}
    if not torch.cuda.is_available():
        print("[gpu-check] no CUDA device: nothing to check", file=sys.stderr)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        return 1
    result["gpu"] = torch.cuda.get_device_name(0)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="transcamp-gpu-check-") as tmp:
        part(result, "cuda_tests", cuda_tests)
        part(result, "amp_training", lambda: amp_training(Path(tmp)))
        part(result, "bench_speed", lambda: speed(Path(tmp)))
    result["seconds_total"] = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str) + "\n")
    ok = all(result[k]["ok"] for k in ("cuda_tests", "amp_training", "bench_speed"))
    print(f"[gpu-check] wrote {args.out}: {'all parts passed' if ok else 'a part FAILED'}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
