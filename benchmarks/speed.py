"""Refinement latency and throughput of SCFlow and the PFA baseline, measured in one process.

    python benchmarks/speed.py [--presets cpu,paper] [--batch-sizes 1,8,32] [--device cpu|cuda|auto]
                               [--repeats 7] [--warmup 2] [--quick] [--out benchmarks/results]

Random-weight models of each preset (speed does not depend on the weights), the shipped demo meshes and
the default renderer (GL on CPU, the PyTorch rasteriser on CUDA). For every (preset, method, batch):
end-to-end `Refiner.refine` (crop, one batched render, network, confidence) after warm-up, median of the
repeats, CUDA synchronised; a per-stage profile (crop, render, fnet, cnet, correlation, per-iteration
lookup / update / upsample / pose head / pose-induced flow, PnP) calling the model's sub-modules on the
same inputs; an optimisation table (each step against its naive version); peak memory per instance in a
fresh subprocess; the targets with pass/miss. A time budget keeps a full CPU run under ~8 minutes and a
CUDA run under ~4: configurations whose predicted cost exceeds what is left are skipped and listed.
Writes OUT/speed.json and OUT/speed.md atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from scflow.hardware import cpu_has_bf16, describe, load_average

sys.path.insert(0, str(Path(__file__).resolve().parent))
import speed_report  # noqa: E402
import speed_stages as st  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
SCHEMA = 1


class Budget:
    """Wall-clock budget of the whole run; `allows(est)` is False once a predicted cost does not fit."""

    def __init__(self, total_s: float):
        self.t0, self.total = time.perf_counter(), total_s
        self.skipped: list[str] = []

    def left(self) -> float:
        return self.total - (time.perf_counter() - self.t0)

    def allows(self, what: str, est_s: float) -> bool:
        if est_s <= self.left():
            return True
        self.skipped.append(f"{what}: predicted {est_s:.0f} s > {max(0.0, self.left()):.0f} s left of the budget")
        return False


def env_meta(dev: torch.device) -> dict:
    meta = describe(dev)
    meta["load_average_start"] = meta.pop("load_average")
    return {**meta, "device": str(dev), "cpu_bf16": cpu_has_bf16()}


class Bench:
    """State shared by the measurements: device, renderer, meshes, scene, one Refiner per model."""

    def __init__(self, args, dev: torch.device):
        from scflow.assets import demo_models_dir
        from scflow.bop.models import load_models
        from scflow.render import create_renderer

        self.args, self.dev = args, dev
        self.meshes = load_models(demo_models_dir())
        self.renderer = create_renderer("auto", device=str(dev))
        for o, m in self.meshes.items():
            self.renderer.add_mesh(o, m)
        n = max(args.batches) if args.quick else st.BASE_INSTANCES
        self.scene = st.make_scene(self.renderer, sorted(self.meshes), max(n, st.PER_IMAGE))
        self.refiners: dict = {}
        self.rows: list[dict] = []

    def refiner(self, preset: str, method: str):
        from scflow.refine import Refiner

        key = (preset, method)
        if key not in self.refiners:
            model, cfg = st.build(preset, method, self.dev)
            ref = Refiner(
                model,
                cfg,
                {"object_ids": sorted(self.meshes)},
                self.meshes,
                device=self.dev,
                renderer=self.renderer,
                batch_size=max(self.args.batches),
            )
            ref.prepare(sorted(self.meshes))
            self.refiners[key] = ref
        return self.refiners[key]

    def row(self, preset: str, method: str, batch: int) -> dict | None:
        for r in self.rows:
            if (r["preset"], r["method"], r["batch"]) == (preset, method, batch):
                return r
        return None

    def estimate_call_s(self, preset: str, method: str, batch: int) -> float | None:
        """Predicted seconds of one refine() of `batch` instances from the nearest smaller measured batch
        (per-object time times batch: an upper bound, as per-object time falls with the batch)."""
        done = [r for r in self.rows if (r["preset"], r["method"]) == (preset, method) and r["batch"] <= batch]
        if not done:
            return None
        r = max(done, key=lambda r: r["batch"])
        return r["e2e"]["median_s_per_call"] * batch / r["batch"]

    # ---------------------------------------------------------------------------------- end to end + stages
    def run_config(self, preset: str, method: str, batch: int) -> dict:
        a = self.args
        ref = self.refiner(preset, method)
        ref.batch_size = batch
        imgs, K, ids, T0, im_idx = self.scene.take(batch)
        m = st.measure(lambda: ref.refine(imgs, K, ids, T0, im_idx), self.dev, a.warmup, a.repeats, a.max_s)
        per = lambda s: 1000.0 * s / batch  # noqa: E731
        stages = {
            k: per(statistics.median(o.timings[k] for o in m["outs"]))
            for k in ("check", "crop", "render", "network", "total")
        }

        def profile():
            tm = st.StageTimer(self.dev)
            inp, _ = st.network_inputs(ref, self.scene, batch, tm)
            st.profile_forward(ref.model, inp, tm)
            return dict(tm.t)

        pm = st.measure(profile, self.dev, 0, a.repeats, a.max_s)
        keys = sorted({k for o in pm["outs"] for k in o})
        prof = {k: per(statistics.median(o.get(k, 0.0) for o in pm["outs"])) for k in keys}
        iters = ref.iters
        row = {
            "device": str(self.dev),
            "preset": preset,
            "method": method,
            "batch": batch,
            "iters": iters,
            "crop_size": ref.crop_size,
            "e2e": {
                "median_s_per_call": m["median_s"],
                "ms_per_object": per(m["median_s"]),
                "objects_per_s": batch / m["median_s"],
                "runs": m["runs"],
                "warmup": a.warmup,
            },
            "refiner_stages_ms_per_object": stages,
            "stages_ms_per_object": prof,
            "per_iteration_ms_per_object": {k: prof[k] / iters for k in st.PER_ITERATION if k in prof},
            "profile_runs": pm["runs"],
        }
        if batch == min(a.batches):  # the profile must reproduce the model's own forward
            tm = st.StageTimer(self.dev)
            inp, _ = st.network_inputs(ref, self.scene, batch, tm)
            with torch.inference_mode():
                T_fwd = ref.model(*inp, iters=iters)["poses"][-1]
            T_prof = st.profile_forward(ref.model, inp, tm)
            row["profile_check_max_abs_diff"] = float((T_fwd - T_prof).abs().max())
        self.rows.append(row)
        e = row["e2e"]
        print(
            f"[{self.dev.type}] {preset:5s} {method:6s} batch {batch:3d}: {e['ms_per_object']:8.2f} ms/object "
            f"{e['objects_per_s']:7.1f} obj/s ({e['runs']} runs)",
            flush=True,
        )
        return row

    # ---------------------------------------------------------------------------------- optimisation steps
    def ablations(self, preset: str, batch: int, budget: Budget) -> list[dict]:
        from scflow.model.corr import CorrBlock

        a, dev = self.args, self.dev
        ref = self.refiner(preset, "scflow")
        model, cfg = ref.model, ref.cfg
        inp, (ids, T, Kc) = st.network_inputs(ref, self.scene, batch)
        S, out = ref.crop_size, []
        ms = lambda s: 1000.0 * s / batch  # noqa: E731
        meas = lambda fn, rep=a.repeats: st.measure(fn, dev, a.warmup, rep, a.max_s)["median_s"]  # noqa: E731

        def add(step, base, opt, note="", base_name="off", opt_name="on"):
            out.append(
                {
                    "step": step,
                    "preset": preset,
                    "batch": batch,
                    "device": str(dev),
                    "baseline": base_name,
                    "optimised": opt_name,
                    "baseline_ms_per_object": None if base is None else ms(base),
                    "optimised_ms_per_object": None if opt is None else ms(opt),
                    "speedup": None if (base is None or opt is None) else base / opt,
                    "note": note,
                }
            )

        # 1. Rendering: every instance of the chunk in one call vs one call per instance.
        batched = meas(lambda: self.renderer.render(ids, T, Kc, (S, S)))
        single = meas(
            lambda: [self.renderer.render([ids[i]], T[i : i + 1], Kc[i : i + 1], (S, S)) for i in range(batch)]
        )
        add(
            "batched rendering",
            single,
            batched,
            f"{type(self.renderer).__name__}",
            "one call per instance",
            "one call for the chunk",
        )
        # 2. Correlation: one batched matmul and the pyramid built once vs per sample and per iteration.
        with torch.inference_mode():
            f_r, f_q = model.fnet(torch.cat([inp[1], inp[0]], 0)).chunk(2, 0)
            once = meas(lambda: CorrBlock(f_r, f_q, cfg.corr_levels, cfg.corr_radius))
            naive = meas(lambda: st.naive_correlation(f_r, f_q, cfg.corr_levels, cfg.iters), min(3, a.repeats))
            add(
                "correlation: batched matmul, pyramid once",
                naive,
                once,
                f"all {cfg.iters} iterations; naive = a matmul per sample and a new pyramid per iteration",
                "per sample, per iteration",
                "batched, once",
            )
            # 3. Lookup: vectorised grid_sample vs a Python loop over source pixels (one iteration).
            corr = CorrBlock(f_r, f_q, cfg.corr_levels, cfg.corr_radius)
            hs = S // 8
            g = torch.Generator(device="cpu").manual_seed(0)
            coords = (
                torch.stack(torch.meshgrid(torch.arange(hs), torch.arange(hs), indexing="xy"))[None].float()
                + torch.randn(batch, 2, hs, hs, generator=g)
            ).to(dev)
            vec = meas(lambda: corr(coords))
            npx = a.naive_pixels
            t0 = time.perf_counter()
            ref_rows, n = st.naive_lookup(corr.pyramid, coords, cfg.corr_radius, npx)
            st.sync(dev)
            naive_px = (time.perf_counter() - t0) / n  # seconds per source pixel
            want = corr(coords).permute(0, 2, 3, 1).reshape(-1, ref_rows.shape[1])[:n]
            diff = float((want - ref_rows).abs().max())
            add(
                "lookup without Python loops over pixels",
                naive_px * batch * hs * hs,
                vec,
                f"one iteration; naive timed on {n} pixels and scaled to {batch}x{hs}x{hs}; max |diff| {diff:.1e}",
                "loop over pixels",
                "one grid_sample per level",
            )

        net_s = self._network_s(preset, batch)
        fwd_est = 2 * min((a.warmup + a.repeats) * net_s, 1.5 * a.max_s + net_s)  # two capped measurements
        fwd = lambda: model(*inp, iters=cfg.iters)  # noqa: E731
        # 4. channels_last.
        if budget.allows(f"{preset} channels_last ablation", fwd_est):
            with torch.inference_mode():
                off = meas(fwd)
                model.to(memory_format=torch.channels_last)
                cl = tuple(x.contiguous(memory_format=torch.channels_last) if x.ndim == 4 else x for x in inp)
                on = meas(lambda: model(*cl, iters=cfg.iters))
                model.to(memory_format=torch.contiguous_format)
            add("channels_last", off, on, "network forward")
        # 5. Reduced precision autocast (geometry stays float32).
        from scflow.runtime import autocast

        precs = ["bf16", "fp16"] if dev.type == "cuda" else (["bf16"] if cpu_has_bf16() else [])
        if not precs:
            add(
                "bf16 autocast",
                None,
                None,
                "skipped: this CPU has neither AMX-BF16 nor AVX512-BF16 (bf16 would be emulated and slower)",
                "fp32",
                "bf16",
            )
        for p in precs:
            if budget.allows(f"{preset} {p} ablation", fwd_est / 2):
                with torch.inference_mode():
                    base = meas(fwd)
                    with autocast(dev, p):
                        lo = meas(fwd)
                add(f"{p} autocast", base, lo, "network forward", "fp32", p)
        # 6. torch.compile of the recurrent update block (the part run `iters` times).
        if not a.compile:
            add("torch.compile (update block)", None, None, "skipped (--no-compile / --quick)", "eager", "compiled")
        elif budget.allows(f"{preset} torch.compile ablation", fwd_est / 2 + 120):
            add(*self._compile(model, fwd, meas), "eager", "compiled")
        # 7. Host-device round trips: a forced device->host copy after each iteration's update.
        if budget.allows(f"{preset} round-trip ablation", fwd_est):
            with torch.inference_mode():
                base = meas(fwd)
                hook = model.update.register_forward_hook(_round_trip)
                try:
                    rt = meas(fwd)
                finally:
                    hook.remove()
                note = "network forward; " + self._sync_count(fwd)
            add("no host-device round trips in the loop", rt, base, note, "one .item() per iteration", "none")
        return out

    def _network_s(self, preset: str, batch: int) -> float:
        r = self.row(preset, "scflow", batch) or self.row(preset, "scflow", min(self.args.batches))
        if r is None:
            return 1.0
        return r["refiner_stages_ms_per_object"]["network"] / 1000.0 * batch

    def _compile(self, model, fwd, meas):
        orig = model.update
        try:
            with torch.inference_mode():
                base = meas(fwd)
            t0 = time.perf_counter()
            model.update = torch.compile(orig, dynamic=False)
            with torch.inference_mode():
                fwd()
                compile_s = time.perf_counter() - t0
                comp = meas(fwd)
            return ("torch.compile (update block)", base, comp, f"network forward; compile {compile_s:.0f} s")
        except Exception as e:  # noqa: BLE001 - inductor needs a compiler toolchain; report, do not fail
            msg = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
            return ("torch.compile (update block)", None, None, f"failed: {type(e).__name__}: {msg}")
        finally:
            model.update = orig

    def _sync_count(self, fwd) -> str:
        if self.dev.type != "cuda":
            return "sync count n/a on CPU"
        import warnings

        torch.cuda.set_sync_debug_mode("warn")
        try:
            with warnings.catch_warnings(record=True) as w, torch.inference_mode():
                warnings.simplefilter("always")
                fwd()
        finally:
            torch.cuda.set_sync_debug_mode("default")
        return f"{len(w)} synchronising call(s) in one forward"


def _round_trip(module, inputs, output) -> None:
    """Forward hook: copy a scalar of the flow update to the host (what an `if delta.abs().max() < eps`
    early exit or a per-iteration log would do). Returns None, so the output is unchanged."""
    output[1].sum().item()


# -------------------------------------------------------------------------------------- memory (subprocess)


def _reset_peak_rss() -> bool:
    """Reset the kernel's RSS high-water mark (what ru_maxrss reports) to the current RSS (Linux >= 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _hwm_mb() -> float | None:
    """VmHWM of /proc/self/status (the high-water mark that clear_refs resets), MB; None if unavailable.

    Not ru_maxrss: after exec it still holds the parent process's high-water mark (Linux keeps the
    pre-exec maximum), which made every fresh child report the ~2.2 GB of the benchmark parent."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def memory_child(spec: dict) -> int:
    """Fresh process: load the scene, build the refiner, then ONE refine() of N instances (no warm-up: a
    warmed-up allocator keeps freed memory resident and hides the peak). Prints one JSON line: the peak
    memory of that call above the memory resident just before it (CPU: VmHWM after resetting the
    high-water mark; CUDA: max_memory_allocated), one-offs (GL context, oneDNN) included."""
    import resource

    from scflow.assets import demo_models_dir
    from scflow.bop.models import load_models
    from scflow.refine import Refiner

    dev = torch.device(spec["device"])
    d = np.load(spec["scene"])
    scene = st.Scene(torch.from_numpy(d["images"]), d["K"], d["obj_ids"].tolist(), d["poses"], d["image_index"])
    meshes = load_models(demo_models_dir())
    model, cfg = st.build(spec["preset"], "scflow", dev)
    ref = Refiner(
        model,
        cfg,
        {"object_ids": sorted(meshes)},
        meshes,
        device=dev,
        batch_size=spec["batch"],
        memory_budget_mb=spec.get("budget_mb"),
    )
    ref.prepare(sorted(meshes))
    n = spec["instances"]
    args_n = scene.take(n)
    resettable = dev.type == "cpu" and _reset_peak_rss()

    def peak_of(fn) -> float:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
            torch.cuda.reset_peak_memory_stats(dev)
            base = torch.cuda.memory_allocated(dev)
            fn()
            torch.cuda.synchronize(dev)
            return (torch.cuda.max_memory_allocated(dev) - base) / 2**20
        if _reset_peak_rss() and _hwm_mb() is not None:
            base = _rss_mb()
            fn()
            return _hwm_mb() - base
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        fn()
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 - base

    peak = peak_of(lambda: ref.refine(*args_n))
    measure = (
        "torch.cuda.max_memory_allocated"
        if dev.type == "cuda"
        else "VmHWM after resetting the high-water mark"
        if resettable and _hwm_mb() is not None
        else "ru_maxrss delta (no reset)"
    )
    print(
        json.dumps(
            {
                "preset": spec["preset"],
                "batch": spec["batch"],
                "instances": n,
                "chunk": ref.batch_size,
                "budget_mb": spec.get("budget_mb"),
                "peak_mb": peak,
                "per_instance_mb": peak / n,
                "measure": measure,
            }
        )
    )
    return 0


def run_memory(bench: Bench, spec: dict, scene_path: str, timeout: float) -> dict:
    spec = {**spec, "device": str(bench.dev), "scene": scene_path}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--memory-child", json.dumps(spec)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {**spec, "error": f"timed out after {timeout:.0f} s"}
    if p.returncode != 0:
        return {**spec, "error": (p.stderr.strip().splitlines() or ["?"])[-1][:200]}
    out = json.loads(p.stdout.strip().splitlines()[-1])
    if out["budget_mb"] is not None:
        out["within_budget"] = out["peak_mb"] <= out["budget_mb"]
    return out


def _marginals(memory: list[dict]) -> None:
    """marginal_mb_per_instance = (peak(B) - peak(1)) / (B - 1) between fresh processes of one preset."""
    ones = {q["preset"]: q["peak_mb"] for q in memory if "error" not in q and q["instances"] == 1}
    for q in memory:
        if "error" not in q and q["instances"] > 1 and q["preset"] in ones and q.get("budget_mb") is None:
            q["marginal_mb_per_instance"] = (q["peak_mb"] - ones[q["preset"]]) / (q["instances"] - 1)


# -------------------------------------------------------------------------------------- main


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--methods", default="scflow,pfa")
    ap.add_argument("--batch-sizes", default="1,8,32")
    ap.add_argument("--device", default="auto", help="cpu | cuda | auto")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="2 repeats, 1 warm-up, short caps, no compile (smoke test)")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--time-budget-s", type=float, default=None, help="default 450 (CPU) / 220 (CUDA)")
    ap.add_argument("--max-s", type=float, default=None, help="cap per measurement (default 12 s, quick 2 s)")
    ap.add_argument("--ablation-batch", type=int, default=8)
    ap.add_argument("--naive-pixels", type=int, default=None, help="pixels the per-pixel lookup is timed on")
    ap.add_argument("--memory-budget-mb", type=float, default=512.0)
    ap.add_argument("--memory-instances", type=int, default=1000)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--memory-child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    a.presets = [p for p in a.presets.split(",") if p]
    a.methods = [m for m in a.methods.split(",") if m]
    a.batches = sorted({int(b) for b in a.batch_sizes.split(",") if b})
    if a.quick:
        a.repeats, a.warmup = min(a.repeats, 2), min(a.warmup, 1)
        a.memory_instances = min(a.memory_instances, 12)
    a.max_s = a.max_s or (1.0 if a.quick else 12.0)
    a.naive_pixels = a.naive_pixels or (8 if a.quick else 128)
    a.compile = not (a.no_compile or a.quick)
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.memory_child:
        return memory_child(json.loads(a.memory_child))
    from scflow.io_utils import write_json_atomic, write_text_atomic
    from scflow.runtime import resolve_device

    dev = resolve_device(a.device)
    if dev.type == "cuda" and "paper" in a.presets and not a.quick:
        a.batches = sorted(set(a.batches) | {16})  # the H100/H200 target is at batch 16
    budget = Budget(a.time_budget_s or (220.0 if dev.type == "cuda" else 450.0))
    meta = env_meta(dev)
    bench = Bench(a, dev)
    abl_batch = max([b for b in a.batches if b <= a.ablation_batch] or [min(a.batches)])
    ablations, memory = [], []

    def e2e(batches):
        for b in batches:
            for p in a.presets:
                for m in a.methods:
                    call = bench.estimate_call_s(p, m, b)
                    # e2e and profile are each capped near 1.5 max_s plus one call; one more for the check
                    est = 0.0 if call is None else 2 * min(call * (a.warmup + a.repeats), 1.5 * a.max_s + call)
                    if budget.allows(f"{p} {m} batch {b}", est):
                        bench.run_config(p, m, b)

    e2e([b for b in a.batches if b <= 8] or a.batches[:1])
    for p in a.presets:
        if "scflow" in a.methods:
            ablations += bench.ablations(p, abl_batch, budget)
    e2e([b for b in a.batches if b > 8])
    if not a.no_memory and "scflow" in a.methods:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "scene.npz")
            s = bench.scene
            np.savez(
                path,
                images=s.images.numpy(),
                K=s.K,
                obj_ids=np.array(s.obj_ids),
                poses=s.poses,
                image_index=s.image_index,
            )
            for b in a.batches:
                for p in a.presets:
                    call = bench.estimate_call_s(p, "scflow", b) or 1.0
                    if budget.allows(f"memory {p} batch {b}", 15 + 2 * call):
                        memory.append(
                            run_memory(
                                bench, {"preset": p, "batch": b, "instances": b}, path, min(600.0, 60 + 4 * call)
                            )
                        )
            p = a.presets[0] if dev.type == "cpu" or "paper" not in a.presets else "paper"
            n = a.memory_instances
            call = (bench.estimate_call_s(p, "scflow", max(a.batches)) or 1.0) / max(a.batches)
            if budget.allows(f"memory {p} {n} instances", 15 + call * n):
                memory.append(
                    run_memory(
                        bench,
                        {"preset": p, "batch": max(a.batches), "instances": n, "budget_mb": a.memory_budget_mb},
                        path,
                        60 + 3 * call * n,
                    )
                )
    _marginals(memory)
    meta["load_average_end"] = load_average()
    meta["wall_s"] = time.perf_counter() - budget.t0
    res = {
        "schema": SCHEMA,
        "meta": meta,
        "settings": {
            k: getattr(a, k)
            for k in (
                "presets",
                "methods",
                "batches",
                "repeats",
                "warmup",
                "quick",
                "max_s",
                "memory_budget_mb",
                "memory_instances",
            )
        },
        "results": bench.rows,
        "ratios": speed_report.ratios(bench.rows),
        "structural_ratios": speed_report.structural_ratios(bench.rows),
        "ablations": ablations,
        "memory": memory,
        "skipped": budget.skipped,
    }
    res["targets"] = speed_report.targets(res)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "speed.json", res)
    write_text_atomic(out / "speed.md", speed_report.markdown(res))
    print(f"wrote {out / 'speed.json'} and {out / 'speed.md'} ({meta['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
