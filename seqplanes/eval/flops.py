"""Network cost benchmark: parameters, counted GFLOPs and median CPU latency of the per-frame encode and
the pair head per preset and input size, next to the machine's practical fp32 matmul peak."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence

import torch
from torch.utils.flop_counter import FlopCounterMode

from seqplanes.model.config import PRESETS, ModelConfig
from seqplanes.model.network import Network
from seqplanes.progress import Progress, no_progress


def median_ms(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall-clock milliseconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def counted_gflops(fn: Callable[[], object]) -> float:
    """GFLOPs of one ``fn()`` call as torch's flop counter sees them (matmuls, convolutions, attention;
    element-wise ops, ``grid_sample`` and normalisation are not counted)."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops() / 1e9


def matmul_peak_gflops(n: int = 4096, repeats: int = 5) -> float:
    """Practical fp32 peak: GFLOP/s of the fastest of ``repeats`` ``n x n`` matmuls (2 n^3 FLOPs) after a
    warm-up. The best run, not the median: on a shared machine it is the closest to what the cores can do."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def bench_network(network: Network, size: tuple[int, int], repeats: int = 5) -> dict:
    """Cost of ``network`` at ``size = (W, H)`` for one frame / one pair, in eval mode without gradients."""
    W, H = size
    images = torch.rand(1, 3, H, W)
    K = torch.tensor([[0.8 * W, 0.0, W / 2], [0.0, 0.8 * W, H / 2], [0.0, 0.0, 1.0]])[None]
    network = network.eval()
    with torch.no_grad():
        enc = network.encode(images, K)
        enc_b = network.encode(images.flip(-1), K)
        encode = lambda: network.encode(images, K)
        pair = lambda: network.pair(enc, enc_b)
        return {
            "params": sum(p.numel() for p in network.parameters()),
            "gflops_encode": counted_gflops(encode),
            "gflops_pair": counted_gflops(pair),
            "ms_encode": median_ms(encode, repeats),
            "ms_pair": median_ms(pair, repeats),
        }


def bench(presets: Sequence[str], sizes: Sequence[tuple[int, int]], repeats: int = 5,
          progress: Progress = no_progress, peak_n: int = 4096) -> dict:
    """``{"peak_gflops": G, "results": [{"preset", "size", "params", "gflops_encode", "gflops_pair",
    "ms_encode", "ms_pair"}, ...]}`` for every preset x size (randomly initialised networks: cost does not
    depend on the weights). Threads are whatever the caller set (the CLI uses 2); ``peak_n`` is the size of
    the peak-measuring matmul."""
    unknown = [p for p in presets if p not in PRESETS]
    if unknown:
        raise ValueError(f"unknown preset(s) {unknown}; choose from {list(PRESETS)}")
    peak = matmul_peak_gflops(peak_n)
    results = []
    jobs = [(p, s) for p in presets for s in sizes]
    networks: dict[str, Network] = {}
    for preset, size in progress(jobs, desc="bench", total=len(jobs)):
        if preset not in networks:
            torch.manual_seed(0)
            networks = {preset: Network(ModelConfig.preset(preset))}  # one model in memory at a time
        row = bench_network(networks[preset], size, repeats)
        results.append({"preset": preset, "size": f"{size[0]}x{size[1]}", **row})
    return {"peak_gflops": peak, "results": results}


def format_table(report: dict) -> str:
    """Plain-text table of a :func:`bench` report, with achieved GFLOP/s as a share of the peak."""
    peak = report["peak_gflops"]
    head = (f"{'preset':<7} {'size':>8} {'params':>8} {'GFLOPs enc':>10} {'ms enc':>8} {'% peak':>6} "
            f"{'GFLOPs pair':>11} {'ms pair':>8}")
    lines = [f"fp32 matmul peak: {peak:.1f} GFLOP/s", head, "-" * len(head)]
    for r in report["results"]:
        share = 100 * r["gflops_encode"] / (r["ms_encode"] * 1e-3) / peak
        lines.append(f"{r['preset']:<7} {r['size']:>8} {r['params'] / 1e6:>7.1f}M {r['gflops_encode']:>10.2f} "
                     f"{r['ms_encode']:>8.1f} {share:>5.0f}% {r['gflops_pair']:>11.4f} {r['ms_pair']:>8.2f}")
    return "\n".join(lines)
