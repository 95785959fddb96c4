"""
Forward cost of the four networks against the number of agents M, next to a plain full
self-attention encoder over the agents (the quadratic reference).

    python bench/bench_models.py            # full run: M in {5, ..., 1000}, batch 64, 1 CPU thread
    python bench/bench_models.py --ms 5 50 --min-time 0.1   # quick look

What is measured, per model and M (inputs: ego, others ~ N(0, 1), every agent present):
- latency: time of one forward pass under torch.no_grad(), after 3 warm-up passes; the median over
  at least --min-repeats passes and at least --min-time seconds of passes (all passes are kept in
  the JSON). With one intra-op thread
  the whole pass runs on the calling thread, so its CPU time (time.thread_time: user + system) is
  the latency on an idle core; this is the headline figure ("latency_ms"), because on a shared
  machine wall time also counts the time spent waiting for a core. Wall time is kept too
  ("wall_ms"). At each M the models run one after the other, each its whole series.
  Allocator (--malloc): by default ("reuse") glibc is told through mallopt to keep freed memory
  for reuse. Left alone, glibc hands it back to the kernel (heap trimming, munmap of large blocks)
  and the next pass faults in fresh pages that the kernel must zero, system time that grows with
  the tensors. Caching allocators (PyTorch's CUDA one, jemalloc, tcmalloc) keep the memory too;
  this measures the networks' arithmetic. --malloc default times glibc as it comes.
- peak memory: extra resident memory (RSS) of the process during one forward pass, above the RSS
  just before it (model and inputs already allocated), i.e. activations and temporaries. Measured
  in a child process started with MALLOC_MMAP_THRESHOLD_=65536, so glibc serves every tensor above
  64 KiB with its own mmap and returns it to the system when freed (RSS then follows live tensor
  memory instead of the allocator's cache); the kernel's peak-RSS counter (VmHWM) is reset through
  /proc/self/clear_refs right before the pass. Linux only.
- references: a full self-attention encoder over the agents (class FullSelfAttention), once through
  nn.MultiheadAttention's general path (scaled_dot_product_attention, the CPU flash kernel) and once
  through PyTorch's default inference fast path; the speed-up target is judged against the first.
  Self-attention cannot fold W_k and W_v as DecisionPerceiver's latent attention does (its queries
  are the agents, not parameters), so both references project every agent to Q, K and V.

Writes bench/results/models.json and bench/results/models.png (log-log; --stem renames them) and
prints Markdown tables.
"""

import argparse
import ctypes
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn as nn

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from baselines import MODELS  # noqa: E402
from perceiver import (PolicyValueMLPs, AgentEncoder, PerceiverConfig, init_orthogonal,  # noqa: E402
                       presence, zero_absent)

N_ACTIONS = 9
DEFAULT_MS = (5, 10, 20, 50, 100, 200, 500, 1000)
REFERENCE = "full_self_attention"            # nn.MultiheadAttention's general path: the flash kernel
FASTPATH = "full_self_attention_fastpath"    # PyTorch's default self-attention inference path
REFERENCES = (REFERENCE, FASTPATH)


class FullSelfAttention(nn.Module):
    """REFERENCE ONLY, not one of the project's models: DecisionPerceiver with the latent queries
    replaced by the agents themselves. Same agent encoder (MLP + LayerNorm, width 128), one
    nn.MultiheadAttention(128, 4 heads) in which every agent attends to every agent (O(M^2)), a
    masked mean over the agents to get a fixed size, then the same heads. The only difference from
    DecisionPerceiver is who asks the queries: M agents instead of N = 4 latents.

    fastpath=False: the attention runs through F.multi_head_attention_forward ->
    scaled_dot_product_attention (flash kernel on CPU, scores never materialised): self-attention as
    cheap as nn.MultiheadAttention makes it, the reference for the target. fastpath=True: PyTorch's default inference
    fast path for self-attention (torch._native_multi_head_attention), which materialises the
    (B*h, M, M) scores and a masked softmax over them; that is what a plain nn.MultiheadAttention
    self-attention does under torch.no_grad() in eval mode."""

    def __init__(self, n_actions, ego_dim=6, agent_dim=6, latent_dim=128, n_heads=4, hidden=128,
                 fastpath=False):
        super().__init__()
        config = PerceiverConfig(n_actions, ego_dim, agent_dim, latent_dim=latent_dim, n_heads=n_heads,
                                 hidden=hidden)
        self.fastpath = fastpath
        self.encoder = AgentEncoder(config)
        self.attn = nn.MultiheadAttention(latent_dim, n_heads, batch_first=True)
        self.policy_value = PolicyValueMLPs(latent_dim + ego_dim, n_actions, hidden)
        init_orthogonal(self, self.policy_value)

    def forward(self, ego, others, mask):
        present = presence(mask)                                  # (B, M)
        tokens = self.encoder(zero_absent(others, present))       # (B, M, D)
        ignore = ~present & present.any(dim=1, keepdim=True)      # (B, M), nobody present: ignore nothing
        default = torch.backends.mha.get_fastpath_enabled()
        torch.backends.mha.set_fastpath_enabled(self.fastpath)
        try:
            mixed, _ = self.attn(tokens, tokens, tokens, key_padding_mask=ignore, need_weights=False)  # (B, M, D)
        finally:
            torch.backends.mha.set_fastpath_enabled(default)
        weight = present.to(mixed.dtype).unsqueeze(-1)            # (B, M, 1)
        pooled = (mixed * weight).sum(1) / weight.sum(1).clamp(min=1.0)  # (B, M, D) -> (B, D)
        return self.policy_value(torch.cat([pooled, ego], dim=-1))


def build(name):
    torch.manual_seed(0)
    if name in REFERENCES:
        model = FullSelfAttention(N_ACTIONS, fastpath=(name == FASTPATH))
    else:
        model = MODELS[name](N_ACTIONS)
    return model.eval()


def make_inputs(batch, M):
    g = torch.Generator().manual_seed(M)
    ego = torch.randn(batch, 6, generator=g)
    others = torch.randn(batch, M, 6, generator=g)
    mask = torch.ones(batch, M, dtype=torch.bool)
    return ego, others, mask


def time_forward(model, inputs, min_repeats, min_time, warmup=3, max_repeats=1000):
    """([wall seconds per pass], [thread CPU seconds per pass]) after `warmup` untimed passes."""
    wall, cpu = [], []
    with torch.no_grad():
        for _ in range(warmup):
            model(*inputs)
        while len(cpu) < min_repeats or (sum(cpu) < min_time and len(cpu) < max_repeats):
            start, start_cpu = time.perf_counter(), time.thread_time()
            model(*inputs)
            cpu.append(time.thread_time() - start_cpu)
            wall.append(time.perf_counter() - start)
    return wall, cpu


def _status_bytes(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(field)


def memory_worker(name, ms, batch):
    """Runs in the child process: prints {M: peak extra RSS bytes of one forward pass}."""
    torch.set_num_threads(1)
    model = build(name)
    result = {}
    with torch.no_grad():
        for M in ms:
            inputs = make_inputs(batch, M)
            model(*inputs)  # warm-up (lazy initialisation inside torch)
            gc.collect()
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # reset VmHWM (peak RSS) to the current RSS
            before = _status_bytes("VmRSS")
            out = model(*inputs)
            result[M] = _status_bytes("VmHWM") - before
            del out, inputs
    print(json.dumps(result))


def measure_memory(name, ms, batch):
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", MALLOC_TRIM_THRESHOLD_="0",
               OMP_NUM_THREADS="1")
    cmd = [sys.executable, __file__, "--memory-worker", name, "--batch", str(batch), "--ms", *map(str, ms)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return {int(k): v for k, v in json.loads(out.strip().splitlines()[-1]).items()}


def keep_freed_memory():
    """glibc: serve big blocks from the heap and never trim it, so freed tensor memory is reused."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        if libc.mallopt(M_MMAP_THRESHOLD, 2**30) and libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1):
            return "glibc, mallopt M_MMAP_THRESHOLD=2**30, M_TRIM_THRESHOLD=2**31-1 (freed memory reused)"
    except (OSError, AttributeError):
        pass
    print("warning: mallopt unavailable, timing with the default allocator", file=sys.stderr)
    return "default (mallopt unavailable)"


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def write_atomic(path, write):
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def plot(payload, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results, ms, settings = payload["models"], payload["settings"]["ms"], payload["settings"]
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, r in results.items():
        style = {REFERENCE: dict(ls="--", color="k"), FASTPATH: dict(ls=":", color="k")}.get(name, {})
        label = f"{name} (reference)" if name in REFERENCES else name
        ax_t.plot(ms, [r["latency_ms"][M] for M in ms], marker="o", label=label, **style)
        if r.get("peak_mem_mib"):
            ax_m.plot(ms, [max(r["peak_mem_mib"][M], 1e-2) for M in ms], marker="o", label=label, **style)
    if "decision_perceiver" in results and 100 in ms:  # guide line through DecisionPerceiver's M = 100 point
        t100 = results["decision_perceiver"]["latency_ms"][100]
        ax_t.plot(ms, [t100 * M / 100 for M in ms], color="0.6", lw=0.8, label="slope 1 (linear)")
    for ax, ylabel in ((ax_t, "forward latency [ms] (median thread CPU time)"), (ax_m, "peak extra RSS [MiB]")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("number of agents M")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    ax_t.legend(fontsize=8)
    fig.suptitle(f"batch {settings['batch']}, CPU, {settings['threads']} thread, torch.no_grad(); "
                 f"malloc: {settings['malloc_mode']}")
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))


def summarize(results, ms):
    summary = {}
    if not (100 in ms and 1000 in ms):
        return summary
    for key, suffix in (("latency_ms", ""), ("wall_ms", "_wall")):
        for name, r in results.items():
            summary[f"{name}_linearity_ratio{suffix}"] = r[key][1000] / r[key][100] / 10
        for ref in REFERENCES:
            if ref in results and "decision_perceiver" in results:
                summary[f"speedup_vs_{ref}_at_1000{suffix}"] = (
                    results[ref][key][1000] / results["decision_perceiver"][key][1000])
    return summary


def report(payload):
    results, settings, summary = payload["models"], payload["settings"], payload["summary"]
    ms, names = settings["ms"], list(results)
    label = {n: (f"{n} (ref.)" if n in REFERENCES else n) for n in names}

    def table(key, fmt):
        print("| M | " + " | ".join(label[n] for n in names) + " |")
        print("|---" * (len(names) + 1) + "|")
        for M in ms:
            print(f"| {M} | " + " | ".join(fmt.format(results[n][key][M]) for n in names) + " |")

    where = f"batch {settings['batch']}, {settings['threads']} thread, CPU: {settings['cpu']}"
    print(f"\nForward latency [ms], thread CPU time, median, {where}, malloc {settings['malloc_mode']}\n")
    table("latency_ms", "{:.2f}")
    print(f"\nForward latency [ms], wall time, median, {where}\n")
    table("wall_ms", "{:.2f}")
    if all(results[n].get("peak_mem_mib") for n in names):
        print(f"\nPeak extra RSS during one forward [MiB], batch {settings['batch']}\n")
        table("peak_mem_mib", "{:.1f}")
    if "decision_perceiver_linearity_ratio" in summary:
        ratio = summary["decision_perceiver_linearity_ratio"]
        print(f"\nDecisionPerceiver linearity ratio time(1000)/time(100)/10 = {ratio:.2f} "
              f"(target <= 1.3: {'met' if ratio <= 1.3 else 'NOT met'})")
        for ref, what in ((REFERENCE, "nn.MultiheadAttention, SDPA flash kernel"), (FASTPATH, "PyTorch MHA fast path")):
            if f"speedup_vs_{ref}_at_1000" in summary:
                speedup = summary[f"speedup_vs_{ref}_at_1000"]
                target = f" (target >= 10: {'met' if speedup >= 10 else 'NOT met'})" if ref == REFERENCE else ""
                print(f"speed-up over full self-attention ({what}) at M=1000 = {speedup:.1f}x{target}")
        print("wall-time figures: linearity ratio "
              f"{summary['decision_perceiver_linearity_ratio_wall']:.2f}"
              + "".join(f", speed-up vs {ref} {summary[f'speedup_vs_{ref}_at_1000_wall']:.1f}x"
                        for ref in REFERENCES if f"speedup_vs_{ref}_at_1000_wall" in summary))
        for name in names:
            print(f"  linearity ratio {name}: {summary[f'{name}_linearity_ratio']:.2f}")


def load(path):
    """The JSON written by a run, with the M keys turned back into ints."""
    payload = json.loads(path.read_text())
    for r in payload["models"].values():
        for key, value in r.items():
            if isinstance(value, dict):
                r[key] = {int(M): v for M, v in value.items()}
    return payload


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    parser.add_argument("--ms", type=int, nargs="+", default=list(DEFAULT_MS))
    parser.add_argument("--models", nargs="+", default=list(MODELS) + list(REFERENCES),
                        choices=list(MODELS) + list(REFERENCES))
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--min-repeats", type=int, default=9)
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds of timed passes at least")
    parser.add_argument("--no-memory", action="store_true")
    parser.add_argument("--malloc", choices=("reuse", "default"), default="reuse",
                        help="reuse: keep freed memory in the heap (mallopt); default: glibc as it comes")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results")
    parser.add_argument("--stem", default="models", help="output files: OUT/STEM.json, OUT/STEM.png")
    parser.add_argument("--replot", action="store_true", help="redraw and reprint OUT/STEM.json, measure nothing")
    parser.add_argument("--memory-worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_worker:
        return memory_worker(args.memory_worker, args.ms, args.batch)
    json_path, png_path = args.out / f"{args.stem}.json", args.out / f"{args.stem}.png"
    if args.replot:
        payload = load(json_path)
        plot(payload, png_path)
        report(payload)
        return

    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    malloc = keep_freed_memory() if args.malloc == "reuse" else "glibc default"
    ms = sorted(args.ms)
    models = {name: build(name) for name in args.models}
    results = {name: {"params": sum(p.numel() for p in model.parameters()),
                      "latency_ms": {}, "wall_ms": {}, "latency_ms_repeats": {},
                      "cpu_ms_all": {}, "wall_ms_all": {}, "peak_mem_mib": {}}
               for name, model in models.items()}
    for M in ms:
        inputs = make_inputs(args.batch, M)
        for name, model in models.items():
            wall, cpu = time_forward(model, inputs, args.min_repeats, args.min_time)
            r = results[name]
            r["latency_ms"][M] = 1e3 * statistics.median(cpu)
            r["wall_ms"][M] = 1e3 * statistics.median(wall)
            r["latency_ms_repeats"][M] = len(cpu)
            r["cpu_ms_all"][M] = [round(1e3 * t, 4) for t in cpu]
            r["wall_ms_all"][M] = [round(1e3 * t, 4) for t in wall]
            print(f"{name:20s} M={M:5d}  cpu {r['latency_ms'][M]:9.3f} ms  wall {r['wall_ms'][M]:9.3f} ms"
                  f"  ({len(cpu)} passes)", flush=True)
    if not args.no_memory:
        for name in models:
            results[name]["peak_mem_mib"] = {M: b / 2**20 for M, b in measure_memory(name, ms, args.batch).items()}

    settings = {"batch": args.batch, "threads": torch.get_num_threads(), "ms": ms, "n_actions": N_ACTIONS,
                "min_repeats": args.min_repeats, "min_time_s": args.min_time, "warmup": 3,
                "statistic": "median", "malloc_mode": args.malloc, "malloc": malloc,
                "latency_clock": "time.thread_time (CPU time of the calling thread)",
                "torch": torch.__version__, "python": platform.python_version(),
                "cpu": cpu_name(), "cpu_count": os.cpu_count(),
                "load_average_after": os.getloadavg(),
                "inputs": "ego, others ~ N(0,1); every agent present",
                "memory": None if args.no_memory else
                "peak extra RSS of one forward (child process, MALLOC_MMAP_THRESHOLD_=65536, "
                "VmHWM reset via /proc/self/clear_refs)",
                "command": " ".join(["python", "bench/bench_models.py"] + sys.argv[1:]),
                "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    payload = {"settings": settings, "models": results, "summary": summarize(results, ms)}
    args.out.mkdir(parents=True, exist_ok=True)
    write_atomic(json_path, lambda tmp: tmp.write_text(json.dumps(payload, indent=2)))
    plot(payload, png_path)
    report(payload)
    print(f"\nwrote {json_path} and {png_path}")


if __name__ == "__main__":
    main()
