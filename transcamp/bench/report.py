"""The report of `transcamp bench accuracy`: each variant's statistics over seeds, and ``results.md``
(one table per capture, with the protocol, budget and hardware it was measured on)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

STATS = (
    "median_translation_error",
    "median_rotation_error_deg",
    "mean_translation_error",
    "mean_rotation_error_deg",
    "recall",
)


def aggregate(records: list[dict], recall_key: str, level_keys: list[str] = ()) -> dict:
    """Statistics of one variant: the mean over seeds (and the spread when there are several);
    ``level_keys`` are further recall levels (the field's), reported as means over seeds."""
    out: dict = {
        "seeds": [r["seed"] for r in records],
        "train_seconds": sum(r["train_seconds"] for r in records),
        "eval_seconds": sum(r["eval_seconds"] for r in records),
        "steps": records[0]["step"],
    }
    per_seed = []
    for r in records:
        s = r["summary"]
        per_seed.append(
            {"seed": r["seed"], **{k: s[k] for k in STATS[:4]}, "recall": s["recall"][recall_key]}
        )
    for key in (*STATS[:4], "recall"):
        values = np.array([p[key] for p in per_seed], dtype=np.float64)
        out[key] = float(values.mean())
        if len(values) > 1:
            out[f"{key}_std"] = float(values.std(ddof=1))
    out["per_seed"] = per_seed
    out["field_recall"] = {k: float(np.mean([r["summary"]["recall"][k] for r in records])) for k in level_keys}
    if records[0].get("refine"):
        out["refined_share"] = float(np.mean([r["refine"]["refined_share"] for r in records]))
        out["refine_ms_per_frame"] = float(np.mean([r["refine"]["ms_per_frame"] for r in records]))
        out["refine_paths"] = {p: sum(r["refine"]["paths"][p] for r in records) for p in records[0]["refine"]["paths"]}
    if records[0].get("choice"):
        out["choices"] = [r["choice"] for r in records]
    graph = records[0]["summary"].get("graph") or {}
    out["edges_in"], out["edges_surviving"] = graph.get("edges_in"), graph.get("edges_surviving")
    return out


def _fmt(value, digits: int = 3, std=None) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    text = f"{value:.{digits}f}"
    return f"{text} ± {std:.{digits}f}" if std is not None else text


def capture_table(cap: dict) -> str:
    """Markdown table of one capture's variants."""
    unit = "su" if cap["units"] == "scene units" else cap["units"]
    thr = cap["recall_threshold"]
    levels = cap.get("field_levels", [])
    level_heads = "".join(f" {lv['translation']:.3g} {unit}, {lv['rotation_deg']:g}° |" for lv in levels)
    head = (
        f"| variant | median t [{unit}] | median R [°] | mean t [{unit}] | mean R [°] | "
        f"recall @ {thr['translation']:g} {unit}, {thr['rotation_deg']:g}° |{level_heads} train [s] |"
    )
    refined = any("refined_share" in v for v in cap["variants"].values())
    if refined:
        head += " refined | refine [ms/frame] |"
    lines = [head, "|---" * (7 + len(levels) + 2 * refined) + "|"]
    rot = 3 if all(v["median_rotation_error_deg"] < 1 for v in cap["variants"].values()) else 2
    for name, v in cap["variants"].items():
        lines.append(
            f"| {name} | {_fmt(v['median_translation_error'], 3, v.get('median_translation_error_std'))} | "
            f"{_fmt(v['median_rotation_error_deg'], rot, v.get('median_rotation_error_deg_std'))} | "
            f"{_fmt(v['mean_translation_error'], 3, v.get('mean_translation_error_std'))} | "
            f"{_fmt(v['mean_rotation_error_deg'], rot, v.get('mean_rotation_error_deg_std'))} | "
            f"{_fmt(100 * v['recall'], 0, 100 * v['recall_std'] if 'recall_std' in v else None)} % | "
            + "".join(f"{_fmt(100 * v['field_recall'][lv['key']], 0)} % | " for lv in levels)
            + f"{v['train_seconds']:.0f} |"
            + (f" {_fmt(100 * v['refined_share'], 0)} % | {_fmt(v['refine_ms_per_frame'], 0)} |" if "refined_share" in v
               else " – | – |" if refined else "")
        )
    return "\n".join(lines)


def choice_text(choice: dict) -> str:
    """``transcamp map``'s choice in a few words (``orbit, correction scale 0, refine {"threshold": 2.0}``)."""
    scale = "" if choice["correction_scale"] is None else f", correction scale {choice['correction_scale']:g}"
    refine = f"refine {json.dumps(choice['refine_settings'])}" if choice["refine"] else "no refinement"
    return f"{choice['preset']}{scale}, {refine}"


def every_nth(n: int, what: str) -> str:
    """``every 4th training frame`` (``consecutive training frames`` for 1)."""
    if n == 1:
        return f"consecutive {what}s"
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"every {n}{suffix} {what}"


def _budget_text(b: dict) -> str:
    test = every_nth(b["test_skip"] or b["skip"], "test frame")
    test += "" if b["test_skip"] else " (the run's skip, as transcamp eval)"
    return (
        f"{b['steps']} steps of {b['batch']} windows of {b['window']} frames taking "
        f"{every_nth(b['skip'], 'training frame')}; test windows of {b['window']} frames taking {test}; "
        f"{b['optimizer']}, lr {b['lr_start']:g} → {b['lr_end']:g} geometric, weight decay {b['weight_decay']:g}; "
        f"backbone {b['backbone']} ({b['backbone_weights']}, frozen, short side {b['short_side']})"
    )


def write_markdown(path: Path, results: dict) -> Path:
    hw = results["hardware"]
    seeds = results["seeds"]
    load = "/".join(f"{x:.1f}" for x in hw["load_average_at_start"]) if hw["load_average_at_start"] else "unknown"
    lines = [
        "# Accuracy on the real captures (`transcamp bench accuracy`)",
        "",
        f"Command: `{results['command']}`",
        "",
        f"Hardware: {hw['cpu']}, {hw['nproc']} cores, GPU: {hw['gpu'] or 'none'}; torch {hw['torch']} "
        f"with {hw['torch_threads']} thread(s); load average at the start {load}. "
        f"Time of all stages, added up: {results['seconds_total']:.0f} s; this invocation: "
        f"{results['seconds_this_invocation']:.0f} s of wall time, {results.get('jobs', 1)} run(s) at a time.",
        "",
        f"Seeds: {', '.join(map(str, seeds))}"
        + (" (each figure: mean ± std over the seeds' values)" if len(seeds) > 1 else "")
        + ".",
        "",
    ]
    for name, cap in results["captures"].items():
        lines += [
            f"## {name}" + (" (validation: training frames only)" if results["validation"] else ""),
            "",
            f"{cap['protocol']}; {cap['train_frames']} train / {cap['test_frames']} "
            f"{'validation' if results['validation'] else 'test'} frames; translation in {cap['units']}. "
            f"Recall: {cap['recall_note']}.",
            "",
            f"Recall at the field's levels (ACE, DSAC*, hloc: 2 cm/2°, 5 cm/5°, 10 cm/10°, 25 cm/2°) in "
            f"{cap['units']}: {cap['field_scale']['note']}. Failures: {cap['failures']}.",
            "",
            f"Budget (every trained variant): {_budget_text(cap['budget'])}. "
            f"Caches (embeddings + view graphs): {cap['prepare_seconds']:.0f} s.",
            "",
        ]
        if cap.get("preset"):
            lines += [f"Preset: `{cap['preset']}` (transcamp/configs/presets/{cap['preset']}.yaml).", ""]
        if cap.get("overrides"):
            lines += ["Overrides: " + " ".join(f"`{o}`" for o in cap["overrides"]), ""]
        lines += [capture_table(cap), ""]
        lines += [f"{variant}: `transcamp map`'s choice on the training frames' validation split: " + "; ".join(
            choice_text(c) for c in v["choices"]) + ".\n" for variant, v in cap["variants"].items() if v.get("choices")]
        lines += [f"![{name} CDF]({Path(cap['cdf']).name})", ""]
    path.write_text("\n".join(lines))
    return path
