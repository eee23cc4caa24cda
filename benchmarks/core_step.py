"""Benchmark of the navigation core's step, stage by stage (prints figures; asserts nothing).

    python benchmarks/core_step.py [--frames 300] [--sizes 1000 10000]

For each map size N the store is pre-filled with N random templates (random headings) and the map
with N
random nodes and edges, then the simulated rover's frames are stepped through the core in absolute
and in
baseline mode, in one run, so that the ratio of template-matching times is measured under the same
conditions. Network sizes are NeuroSLAM's (36 x 36 head direction, 36^3 grid cells).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from skynav.core.navigator import FrameInput, HeadingInput, Navigator
from skynav.core.params import NavParams
from skynav.core.topomap import TopoMap
from skynav.hil.rover_sim import RoverSim, SimConfig


def prefill(nav: Navigator, n: int, rng: np.random.Generator) -> None:
    """N random templates and N random nodes (a chain with a few random extra links)."""
    p = nav.params
    shape = (
        (p.template_width,)
        if p.template_kind == "scanline"
        else (p.template_height, p.template_width)
    )
    for _ in range(n):
        nav.templates.add(
            rng.normal(0.0, 1.0, shape).astype(np.float32), float(rng.uniform(0, 2 * math.pi))
        )
        nav._tmpl_cells.append(rng.uniform(0, 36, 5).astype(np.float32))
    src = np.concatenate([np.arange(n - 1), rng.integers(0, n, n // 10)]).astype(np.int32)
    dst = np.concatenate([np.arange(1, n), rng.integers(0, n, n // 10)]).astype(np.int32)
    keep = src != dst
    pos = np.column_stack([rng.uniform(-500, 500, (n, 3)), rng.uniform(0, 2 * math.pi, n)])
    delta = pos[dst[keep], :3] - pos[src[keep], :3]
    arrays = {
        "pos": pos,
        "template_id": np.arange(n, dtype=np.int32),
        "gc_centre": rng.uniform(0, 36, (n, 3)).astype(np.float32),
        "hd_centre": rng.uniform(0, 36, (n, 2)).astype(np.float32),
        "created_t": np.arange(n, dtype=np.float64),
        "edge_src": src[keep],
        "edge_dst": dst[keep],
        "edge_delta": delta,
        "edge_bearing": np.arctan2(delta[:, 1], delta[:, 0]) % (2 * math.pi),
        "current": np.array([n - 1]),
        "displacement": np.zeros(3),
        "gc_dims": np.array([36, 36, 36]),
        "hd_dims": np.array([36, 36]),
    }
    nav.map = TopoMap.from_arrays(arrays)


def run(mode: str, n: int, frames, kind: str) -> dict[str, np.ndarray]:
    nav = Navigator(NavParams(mode=mode, template_kind=kind))
    prefill(nav, n, np.random.default_rng(1))
    rng = np.random.default_rng(2)
    stages: dict[str, list[float]] = {}
    comparisons = []
    for i, st in enumerate(frames):
        h = HeadingInput(st.heading_rad + math.radians(1) * rng.standard_normal(), 3e-4, True)
        out = nav.step(
            FrameInput(st.image, 0.1, h, speed_mps=st.speed_mps, t_s=st.t_s),
            timer=time.perf_counter,
        )
        if i < 10:  # warm-up (compilation, caches)
            continue
        comparisons.append(out.match_comparisons)
        for k, v in out.stage_s.items():
            stages.setdefault(k, []).append(v * 1e3)
    res = {k: np.array(v) for k, v in stages.items()}
    res["comparisons"] = np.array(comparisons, float)
    res["bytes_per_node"] = np.array([nav.map.nbytes / max(nav.map.n_nodes, 1)])
    return res


def matching_only(n: int, frames, kind: str) -> tuple[float, float, float, float]:
    """Median ms of the template search alone (no image preprocessing), absolute vs baseline, on
    the same store and the same queries: (absolute ms, baseline ms, abs comparisons, base cmp)."""
    from skynav.core.templates import downsample, patch_normalize

    nav = Navigator(NavParams(template_kind=kind))
    prefill(nav, n, np.random.default_rng(1))
    p = nav.params
    queries = []
    for st in frames[:100]:
        small = downsample(st.image, p.template_height, p.template_width)
        queries.append((nav.templates.make_template(patch_normalize(small, p.patch_size)),
                        st.heading_rad))
    ta, tb, ca, cb = [], [], [], []
    for i, (q, h) in enumerate(queries):
        t0 = time.perf_counter()
        ra = nav.templates.match_absolute(q, h, p.k_px_per_rad, p.offset_window_px,
                                          nav.heading_gate_rad, fallback_rho=p.baseline_shift_px)
        t1 = time.perf_counter()
        rb = nav.templates.match_baseline(q, p.baseline_shift_px)
        t2 = time.perf_counter()
        if i >= 5:
            ta.append(t1 - t0)
            tb.append(t2 - t1)
            ca.append(ra.n_comparisons)
            cb.append(rb.n_comparisons)
    return (float(np.median(ta)) * 1e3, float(np.median(tb)) * 1e3, float(np.median(ca)),
            float(np.median(cb)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--kind", default="scanline", choices=["scanline", "patch2d"])
    args = ap.parse_args()
    sim = RoverSim(SimConfig(seed=3, laps=1, side_m=30.0))
    frames = []
    for st in sim.steps():
        frames.append(st)
        if len(frames) >= args.frames + 10:
            break
    order = ["templates", "odometry", "head_direction", "grid_cells", "topomap", "total"]
    print(
        f"core step, {args.kind} templates 64x32, HD 36x36, GC 36^3, {args.frames} frames "
        "(median / p99 ms)"
    )
    for n in args.sizes:
        results = {m: run(m, n, frames, args.kind) for m in ("absolute", "baseline")}
        for mode, r in results.items():
            cells = "  ".join(
                f"{k} {np.median(r[k]):.3f}/{np.percentile(r[k], 99):.3f}" for k in order
            )
            print(
                f"N={n:>6} {mode:<8} {cells}  comparisons/frame {np.median(r['comparisons']):.0f}"
            )
        ratio = np.median(results["baseline"]["templates"]) / np.median(
            results["absolute"]["templates"]
        )
        ma, mb, ca, cb = matching_only(n, frames, args.kind)
        print(f"N={n:>6} matching alone: absolute {ma:.3f} ms ({ca:.0f} comparisons), baseline "
              f"{mb:.3f} ms ({cb:.0f}); baseline/absolute = {mb / ma:.1f}x")
        print(
            f"N={n:>6} template stage incl. preprocessing baseline/absolute = {ratio:.1f}x; "
            f"map bytes/node {results['absolute']['bytes_per_node'][0]:.0f}"
        )


if __name__ == "__main__":
    main()
