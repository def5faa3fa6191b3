"""Targets, ratios and the markdown table of benchmarks/speed.py (pure functions of the results dict)."""

from __future__ import annotations

import json

# (name, preset, method, batch, metric, op, value); "op" <= : at most, >= : at least.
TARGETS = {
    "cpu": [
        (
            "CPU preset, batch 1, 8 iterations, end to end with rendering",
            "cpu",
            "scflow",
            1,
            "ms_per_object",
            "<=",
            30.0,
        ),
        ("CPU preset, batch 32", "cpu", "scflow", 32, "objects_per_s", ">=", 60.0),
        ("paper config (256², 8 iterations), batch 8", "paper", "scflow", 8, "ms_per_object", "<=", 150.0),
    ],
    "cuda": [
        ("paper config, batch 16", "paper", "scflow", 16, "ms_per_object", "<=", 5.0),
        ("paper config, batch 1", "paper", "scflow", 1, "ms_per_object", "<=", 10.0),
    ],
}
RATIO_TARGET = 0.5
STAGE_ORDER = (
    "crop",
    "render",
    "fnet",
    "cnet",
    "correlation",
    "geometry",
    "lookup",
    "update",
    "upsample",
    "pose_head",
    "pose_flow",
    "pnp",
)


def _find(rows, preset, method, batch):
    return next((r for r in rows if (r["preset"], r["method"], r["batch"]) == (preset, method, batch)), None)


def ratios(rows: list[dict]) -> list[dict]:
    """SCFlow / PFA end-to-end time for every (preset, batch) measured with both methods."""
    out = []
    for r in rows:
        if r["method"] != "scflow":
            continue
        p = _find(rows, r["preset"], "pfa", r["batch"])
        if p is not None:
            out.append(
                {
                    "preset": r["preset"],
                    "batch": r["batch"],
                    "scflow_ms_per_object": r["e2e"]["ms_per_object"],
                    "pfa_ms_per_object": p["e2e"]["ms_per_object"],
                    "ratio": r["e2e"]["ms_per_object"] / p["e2e"]["ms_per_object"],
                }
            )
    return out


SHARED_STAGES = ("crop", "render", "fnet", "cnet", "correlation", "geometry")  # same work in SCFlow and PFA
LOOP_STAGES = ("lookup", "update", "upsample", "pose_head", "pose_flow")


def structural_ratios(rows: list[dict]) -> list[dict]:
    """What the method's structure alone allows: SCFlow's shared stages and iteration count, but each
    iteration as costly as one of PFA's and no pose head, over PFA's profiled total. A measured ratio near
    this bound means SCFlow's own iterations are not the problem; a bound above the target means the
    target cannot be met on this machine without making the stages both methods share faster."""
    out = []
    for r in rows:
        p = _find(rows, r["preset"], "pfa", r["batch"]) if r["method"] == "scflow" else None
        if p is None:
            continue
        ps, qs = r["stages_ms_per_object"], p["stages_ms_per_object"]
        shared = sum(ps.get(k, 0.0) for k in SHARED_STAGES)
        pfa_iter = sum(qs.get(k, 0.0) for k in LOOP_STAGES) / p["iters"]
        pfa_total = sum(qs.values())
        out.append(
            {
                "preset": r["preset"],
                "batch": r["batch"],
                "shared_ms": shared,
                "pfa_iteration_ms": pfa_iter,
                "scflow_iteration_ms": sum(ps.get(k, 0.0) for k in LOOP_STAGES) / r["iters"],
                "pnp_ms": qs.get("pnp", 0.0),
                "pfa_profiled_ms": pfa_total,
                "structural_ratio": (shared + r["iters"] * pfa_iter) / pfa_total,
                "profiled_ratio": sum(ps.values()) / pfa_total,
            }
        )
    return out


def dominant(row: dict) -> tuple[str, float, float]:
    """(stage, ms per object, share of the profiled total) of the slowest stage of a row."""
    prof = row["stages_ms_per_object"]
    total = sum(prof.values()) or 1.0
    k = max(prof, key=prof.get)
    return k, prof[k], prof[k] / total


def _verdict(measured, op, value) -> tuple[str, str]:
    if measured is None:
        return "not measured", ""
    ok = measured <= value if op == "<=" else measured >= value
    if op == "<=":
        by = f"{abs(1 - measured / value) * 100:.0f}% {'under' if ok else 'over'}"
    else:
        by = f"{abs(measured / value - 1) * 100:.0f}% {'above' if ok else 'short'}"
    return ("pass" if ok else "miss"), by


def targets(res: dict) -> list[dict]:
    rows, out = res["results"], []
    dev = "cuda" if res["meta"]["device"].startswith("cuda") else "cpu"
    for name, preset, method, batch, metric, op, value in TARGETS[dev]:
        r = _find(rows, preset, method, batch)
        measured = None if r is None else r["e2e"][metric]
        status, by = _verdict(measured, op, value)
        t = {
            "target": name,
            "preset": preset,
            "batch": batch,
            "metric": metric,
            "op": op,
            "value": value,
            "measured": measured,
            "status": status,
            "by": by,
        }
        if status == "miss":
            t["dominant_stage"] = dominant(r)[0]
            t["profile_ms_per_object"] = r["stages_ms_per_object"]
        out.append(t)
    for q in res["ratios"]:
        status, by = _verdict(q["ratio"], "<=", RATIO_TARGET)
        t = {
            "target": f"SCFlow time / PFA time, {q['preset']} batch {q['batch']}",
            "preset": q["preset"],
            "batch": q["batch"],
            "metric": "ratio",
            "op": "<=",
            "value": RATIO_TARGET,
            "measured": q["ratio"],
            "status": status,
            "by": by,
        }
        if status == "miss":
            r = _find(rows, q["preset"], "scflow", q["batch"])
            t["dominant_stage"] = dominant(r)[0]
            t["profile_ms_per_object"] = r["stages_ms_per_object"]
        out.append(t)
    return out


def _f(x, nd=2):
    return "–" if x is None else f"{x:.{nd}f}"


def _profile_line(prof: dict) -> str:
    total = sum(prof.values()) or 1.0
    parts = [f"{k} {prof[k]:.2f} ({100 * prof[k] / total:.0f}%)" for k in sorted(prof, key=prof.get, reverse=True)]
    return ", ".join(parts)


def markdown(res: dict) -> str:
    m = res["meta"]
    L = [
        "# Refinement speed: SCFlow vs the PFA baseline",
        "",
        f"CPU: {m['cpu']} ({m['cpu_count']} cores, torch threads {m['torch_threads']}, bf16 hardware: "
        f"{'yes' if m['cpu_bf16'] else 'no'}); GPU: {m['gpu'] or 'none'}; device: {m['device']}; "
        f"torch {m['torch']}; python {m['python']}.",
        f"Load average at start {json.dumps(m['load_average_start'])}, at end {json.dumps(m['load_average_end'])}; "
        f"run took {m['wall_s']:.0f} s. Settings: {json.dumps(res['settings'])}.",
        "",
        "Random-weight models of each preset; demo meshes; 640x480 images with 4 objects each; initial poses "
        "10° / 21 mm off. Times are medians of the timed runs after warm-up (CUDA synchronised), per object "
        "= per call / batch. PFA = same trunk, free lookup, 12 iterations, then one RANSAC-PnP (EPnP, 3 px, "
        "100 iterations, <= 1000 points) on the final flow.",
        "",
        "## Targets",
        "",
        "| target | measured | target | result | by |",
        "|---|---|---|---|---|",
    ]
    for t in res["targets"]:
        unit = {"ms_per_object": " ms/object", "objects_per_s": " objects/s", "ratio": ""}[t["metric"]]
        L.append(
            f"| {t['target']} | {_f(t['measured'])}{unit if t['measured'] is not None else ''} | "
            f"{t['op']} {t['value']:g}{unit} | {t['status']} | {t['by']} |"
        )
    misses = [t for t in res["targets"] if t["status"] == "miss"]
    if misses:
        L += ["", "Per-stage profile of each miss (ms per object, share of the profiled time):", ""]
        for t in misses:
            L.append(
                f"- {t['target']}: dominated by **{t['dominant_stage']}**: {_profile_line(t['profile_ms_per_object'])}"
            )
    L += [
        "",
        "## End to end (Refiner.refine)",
        "",
        "| preset | method | batch | iters | ms/object | objects/s | runs | crop | render | network |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["results"]:
        e, s = r["e2e"], r["refiner_stages_ms_per_object"]
        L.append(
            f"| {r['preset']} | {r['method']} | {r['batch']} | {r['iters']} | {_f(e['ms_per_object'])} | "
            f"{_f(e['objects_per_s'], 1)} | {e['runs']} | {_f(s['crop'])} | {_f(s['render'])} | "
            f"{_f(s['network'])} |"
        )
    if res["ratios"]:
        L += [
            "",
            "## SCFlow / PFA (same process)",
            "",
            "| preset | batch | SCFlow ms/object | PFA ms/object | ratio |",
            "|---|---|---|---|---|",
        ]
        for q in res["ratios"]:
            L.append(
                f"| {q['preset']} | {q['batch']} | {_f(q['scflow_ms_per_object'])} | "
                f"{_f(q['pfa_ms_per_object'])} | {_f(q['ratio'], 3)} |"
            )
    sr = structural_ratios(res["results"])
    if sr:
        L += [
            "",
            "## How low SCFlow / PFA can go on this machine",
            "",
            "Both methods run the same crop, render, encoders and correlation (shared). SCFlow's structural "
            "saving is fewer iterations (8 vs 12) and no RANSAC-PnP; `structural` is the ratio SCFlow would "
            f"reach with PFA's per-iteration cost and a free pose head (profiled times). Where it is above "
            f"{RATIO_TARGET}, the target needs the shared stages to get faster, not SCFlow's loop.",
            "",
            "| preset | batch | shared ms | SCFlow ms/iteration | PFA ms/iteration | PnP ms | structural | profiled |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for q in sr:
            L.append(
                f"| {q['preset']} | {q['batch']} | {_f(q['shared_ms'])} | {_f(q['scflow_iteration_ms'])} | "
                f"{_f(q['pfa_iteration_ms'])} | {_f(q['pnp_ms'])} | {_f(q['structural_ratio'], 3)} | "
                f"{_f(q['profiled_ratio'], 3)} |"
            )
    L += [
        "",
        "## Per stage (ms per object; per-iteration stages summed over the iterations)",
        "",
        "| preset | method | batch | " + " | ".join(STAGE_ORDER) + " | dominant |",
        "|---|---|---|" + "---|" * (len(STAGE_ORDER) + 1),
    ]
    for r in res["results"]:
        p = r["stages_ms_per_object"]
        d = dominant(r)
        L.append(
            f"| {r['preset']} | {r['method']} | {r['batch']} | "
            + " | ".join(_f(p.get(k)) for k in STAGE_ORDER)
            + f" | {d[0]} ({100 * d[2]:.0f}%) |"
        )
    L += [
        "",
        "## Optimisation steps (each against its naive version)",
        "",
        "| step | preset | batch | baseline | ms/object | optimised | ms/object | speed-up | note |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for a in res["ablations"]:
        sp = "–" if a["speedup"] is None else f"{a['speedup']:.2f}x"
        L.append(
            f"| {a['step']} | {a['preset']} | {a['batch']} | {a['baseline']} | {_f(a['baseline_ms_per_object'], 3)} "
            f"| {a['optimised']} | {_f(a['optimised_ms_per_object'], 3)} | {sp} | {a['note']} |"
        )
    if res["memory"]:
        L += [
            "",
            "## Peak memory (fresh subprocess per configuration)",
            "",
            "| preset | chunk | instances | budget MB | peak MB | peak / instance MB | marginal MB/instance | "
            "within budget |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for q in res["memory"]:
            if "error" in q:
                L.append(
                    f"| {q['preset']} | {q['batch']} | {q['instances']} | {_f(q.get('budget_mb'), 0)} | "
                    f"error: {q['error']} | | | |"
                )
                continue
            wb = q.get("within_budget")
            L.append(
                f"| {q['preset']} | {q['chunk']} | {q['instances']} | {_f(q['budget_mb'], 0)} | "
                f"{_f(q['peak_mb'], 1)} | {_f(q['per_instance_mb'], 2)} | "
                f"{_f(q.get('marginal_mb_per_instance'), 2)} | "
                f"{'–' if wb is None else ('yes' if wb else 'NO')} |"
            )
        L += [
            "",
            "Peak of ONE refine() call (no warm-up) above the memory resident just before it, in a fresh "
            "process per row (model loaded, meshes prepared); one-offs (GL context, oneDNN) included. "
            "marginal = (peak(B) - peak(1)) / (B - 1). CPU: "
            + res["memory"][0].get("measure", "ru_maxrss")
            + "; CUDA: torch.cuda.max_memory_allocated.",
        ]
    if res["skipped"]:
        L += ["", "## Skipped (time budget)", ""] + [f"- {s}" for s in res["skipped"]]
    return "\n".join(L) + "\n"
