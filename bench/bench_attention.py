"""DecisionPerceiver's folded latent attention against nn.MultiheadAttention's own forward, in one run.

    python bench/bench_attention.py                # the paper's sizes, M = 10, one thread (~1 min)
    python bench/bench_attention.py --agents 50

perceiver.LatentCrossAttention holds the parameters of one nn.MultiheadAttention but computes its
attention in a cheaper order (W_k folded into the latent queries, W_v applied after pooling; see its
docstring). The reference here is the same network whose cross-attention calls the module itself
(`nn.MultiheadAttention.forward` with key_padding_mask), the same weights, so both give the same
outputs up to float rounding (checked below before timing). Measured, alternating the two variants
for `--rounds` rounds and reporting medians of thread CPU time (`time.thread_time`: the latency on an
idle core, little moved by other jobs):

  act(B)        one batch-B forward under torch.inference_mode, as a rollout step calls it
  ppo_step      one PPO minibatch step: forward, the losses' log-softmax, backward, gradient clipping
                and a fused Adam step, batch 128 (the paper's minibatch; its update of 24 x 64 samples
                over 10 epochs makes 120 of them)

Results: bench/results/attention.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import ppo  # noqa: E402
import perceiver  # noqa: E402


class ModuleCrossAttention(perceiver.LatentCrossAttention):
    """The reference: the same parameters, attention by nn.MultiheadAttention.forward."""

    def forward(self, tokens, present, need_weights=False):
        B, M, D = tokens.shape
        queries = self.latents.unsqueeze(0).expand(B, -1, -1)            # (N, D) -> (B, N, D)
        any_present = present.any(dim=1)                                  # (B,)
        ignore = ~present & any_present.unsqueeze(1)                      # (B, M)
        out, _ = self.attn(queries, tokens, tokens, key_padding_mask=ignore, need_weights=False)
        return out * any_present.to(out.dtype).view(B, 1, 1), None


def make_pair(n_actions: int, seed: int):
    torch.manual_seed(seed)
    folded = perceiver.DecisionPerceiver(n_actions)
    with torch.no_grad():  # non-zero biases, so that the comparison covers them
        folded.cross_attn.attn.in_proj_bias.normal_()
        folded.cross_attn.attn.out_proj.bias.normal_()
    reference = perceiver.DecisionPerceiver(n_actions)
    reference.cross_attn = ModuleCrossAttention(folded.config)
    reference.load_state_dict(folded.state_dict())
    return folded, reference


def batch(B: int, M: int, present_fraction: float, seed: int):
    g = torch.Generator().manual_seed(seed)
    ego, others = torch.randn(B, 6, generator=g), torch.randn(B, M, 6, generator=g)
    mask = (torch.rand(B, M, generator=g) < present_fraction).float()
    mask[:, 0] = 1.0  # someone present everywhere
    return ego, others, mask


def timed(fn, repeats: int) -> float:
    """Median thread CPU time of fn() in ms, after warm-up."""
    for _ in range(max(3, repeats // 10)):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.thread_time()
        fn()
        samples.append(1e3 * (time.thread_time() - start))
    return statistics.median(samples)


def ppo_step_fn(model, ego, others, mask):
    optimizer = torch.optim.Adam(model.parameters(), lr=0.0, eps=1e-5, fused=True)  # lr 0: weights stay put
    params = list(model.parameters())
    actions = torch.randint(0, model.config.n_actions, (ego.shape[0],), generator=torch.Generator().manual_seed(0))

    def step():
        logits, values = model(ego, others, mask)
        logprob, _ = ppo.logprobs_and_entropy(logits, actions)
        loss = -logprob.mean() + 0.25 * values.pow(2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 0.5)
        optimizer.step()

    return step


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, default=10, help="M, rows of obs['others']")
    parser.add_argument("--present", type=float, default=0.5, help="fraction of the M rows present")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=200, help="timed calls per measurement")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "attention.json")
    args = parser.parse_args()
    torch.set_num_threads(1)

    folded, reference = make_pair(9, seed=0)
    inputs = {B: batch(B, args.agents, args.present, seed=B) for B in (1, 2, 128)}
    with torch.no_grad():  # the same network: equal outputs before anything is timed
        for ego, others, mask in inputs.values():
            for a, b in zip(folded(ego, others, mask), reference(ego, others, mask)):
                torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)

    variants = {"folded": folded, "nn.MultiheadAttention": reference}
    tasks = {f"act(B={B})": (lambda m, B=B: (lambda: ppo.act(m, *inputs[B]))) for B in (1, 2)}
    tasks["ppo_step(B=128)"] = lambda m: ppo_step_fn(m, *inputs[128])
    samples = {(task, name): [] for task in tasks for name in variants}
    for _ in range(args.rounds):
        for task, make in tasks.items():
            for name, model in variants.items():
                samples[task, name].append(timed(make(model), args.repeats))

    print(f"M = {args.agents}, {args.present:.0%} present, one thread, median thread CPU ms over {args.rounds} rounds")
    print(f"{'task':>16} {'folded':>8} {'nn.MHA':>8} {'speed-up':>8}")
    summary = {}
    for task in tasks:
        ms = {name: statistics.median(samples[task, name]) for name in variants}
        speedup = statistics.median(r / f for f, r in zip(samples[task, "folded"], samples[task, "nn.MultiheadAttention"]))
        summary[task] = {"folded_ms": ms["folded"], "module_ms": ms["nn.MultiheadAttention"], "speedup": speedup}
        print(f"{task:>16} {ms['folded']:8.3f} {ms['nn.MultiheadAttention']:8.3f} {speedup:7.2f}x")

    record = {"command": "python bench/bench_attention.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          "python": platform.python_version(), "torch": torch.__version__,
                          "load_avg_1min": os.getloadavg()[0]},
              "settings": vars(args) | {"out": str(args.out)}, "summary": summary,
              "samples": {f"{task} | {name}": v for (task, name), v in samples.items()}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    temporary = args.out.with_name(args.out.name + ".tmp")
    temporary.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(temporary, args.out)
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
