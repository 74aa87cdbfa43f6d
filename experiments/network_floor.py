"""How fast the learned fuser's network could be while its outputs stay bit for bit: the time
of the arithmetic kernels any such forward must still run, on simulated tiles, one thread.

Builds each tile's model inputs as ``LearnedFuser`` does, times the eager forward (per tile
the fastest of ``--repeats``, thread CPU time), then runs one forward per tile under
``torch.profiler`` and adds up, per forward, the self time of the kernels that compute (matrix
products, attention, softmax, layer norm, the residual and bias adds): a forward that gives
the same bits must run the same kernels on the same operands, so only the rest (copies,
concatenations, views, indexing, masks, the dispatch of every op) can go. The profiler adds
a little time to every op, so the kernels' sum is an upper estimate of their own time; the
FLOP floor at this host's single-thread matmul rate is printed beside it.

    .venv/bin/python experiments/network_floor.py [--tiles 24] [--seed 1000000] [--repeats 3]
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from bench_learned import matmul_gflops
from network_compile import best_ms, network_args, simulated_inputs

#: The kernels that compute: their operands and order decide the output's bits.
ARITHMETIC = ("aten::addmm", "aten::mm", "aten::bmm", "aten::_scaled_dot_product_flash_attention_for_cpu",
              "aten::_softmax", "aten::native_layer_norm", "aten::add", "aten::relu", "aten::clamp_min")


def main() -> None:
    args = network_args(__doc__.splitlines()[0], tiles=24, repeats=3)
    model, inputs = simulated_inputs(args.tiles, args.seed)
    best_ms(model, inputs[0], 1)  # warm-up
    eager = statistics.median(best_ms(model, x, args.repeats)[0] for x in inputs)
    flops = []
    with torch.inference_mode():
        for x in inputs:
            counter = FlopCounterMode(display=False)
            with counter:
                model(x)
            flops.append(counter.get_total_flops())
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for x in inputs:
                model(x)
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    per_forward = {e.key: e.self_cpu_time_total / 1e3 / len(inputs) for e in events}
    calls = {e.key: e.count / len(inputs) for e in events}
    profiled = sum(per_forward.values())
    kept = {k: per_forward[k] for k in ARITHMETIC if k in per_forward}
    gflops = matmul_gflops()
    print(f"eager forward: median {eager:.2f} ms over {args.tiles} tiles (thread CPU time)")
    print(f"under the profiler: {profiled:.2f} ms of op self time per forward, "
          f"{sum(calls.values()):.0f} aten events")
    print("| kernel that computes | calls per forward | self ms per forward |")
    print("|---|---|---|")
    for key, ms in sorted(kept.items(), key=lambda kv: -kv[1]):
        print(f"| {key} | {calls[key]:.0f} | {ms:.2f} |")
    print(f"| all of them | {sum(calls[k] for k in kept):.0f} | {sum(kept.values()):.2f} |")
    floor = statistics.median(flops) / (gflops * 1e9) * 1e3
    print(f"FLOPs per forward: median {statistics.median(flops) / 1e6:.1f} M; single-thread matmul "
          f"{gflops:.1f} GFLOP/s, so a floor of {floor:.2f} ms")
    print(f"everything else (what a bit-identical forward could remove): "
          f"{profiled - sum(kept.values()):.2f} ms under the profiler")


if __name__ == "__main__":
    main()
