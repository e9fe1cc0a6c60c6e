"""Throughput of one update of each estimator (timesteps/s): the exact segmental estimator at the
recipe's default sizes (its default primitives, and the amortised encoder of ``preset=amortised``),
and REINFORCE's joint update and SkillVAE pretraining update.

REINFORCE at the paper's sizes by default (8-layer, 128-unit LSTMs, z of 64), and also at the
exact estimator's sizes (the same modules' widths) for a like-for-like ratio; state dim 16,
batch 32 of trajectories with random lengths in [60, 100] (masked). Prints the median over
repeats after warm-up; uses CUDA when present. Run: ``python benchmarks/throughput.py [--threads 2]``.

``OMP_WAIT_POLICY`` defaults to ``PASSIVE`` (set before torch loads OpenMP): on a CPU shared with
other processes, spinning OpenMP workers made 2-thread LSTM updates 3-30x slower than 1 thread.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from tvirl.modules import OptionLengths, TVIModelConfig, make_tvi_modules, option_lengths_from_data  # noqa: E402
from tvirl.objectives import SegmentalTVILoss, SkillVAELoss, TVILoss  # noqa: E402


def make_batch(batch: int, min_len: int, max_len: int, state_dim: int, device: torch.device) -> TensorDict:
    lengths = torch.randint(min_len, max_len + 1, (batch,))
    T = int(lengths.max())
    mask = torch.arange(T)[None] < lengths[:, None]
    obs = torch.randn(batch, T, state_dim).cumsum(1) * 0.05
    action = torch.diff(obs, dim=1, append=obs[:, -1:])
    td = TensorDict({"observation": obs, "action": action, ("collector", "mask"): mask}, [batch, T])
    return td.to(device)


def time_updates(loss, batch: TensorDict, repeats: int, warmup: int) -> list[float]:
    optim = torch.optim.Adam(loss.parameters(), lr=1e-4)
    times = []
    for i in range(warmup + repeats):
        if batch.device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        out = loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        if batch.device.type == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--hidden", type=int, default=128, help="REINFORCE's sizes (default: the paper's)")
    parser.add_argument("--layers", type=int, default=8)
    parser.add_argument("--z-dim", type=int, default=64)
    parser.add_argument("--state-dim", type=int, default=16)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--lengths", type=int, nargs=2, default=(60, 100))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--precision", choices=["fp32", "bf16", "both"], default="both")
    parser.add_argument("--exact-sizes", type=int, nargs=3, metavar=("HIDDEN", "LAYERS", "Z"),
                        default=(TVIModelConfig.hidden_size, TVIModelConfig.num_layers, TVIModelConfig.z_dim),
                        help="the exact estimator's sizes (default: the recipe's, TVIModelConfig's)")
    parser.add_argument("--num-samples", type=int, default=1,
                        help="segmentations per trajectory (>1: leave-one-out baseline, as the recipe's default 2)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    # options of 12 to 16 steps, the authors' duration prior (the timed comparison with their code)
    q, pi, eta = make_tvi_modules(TVIModelConfig(
        args.state_dim, args.state_dim, hidden_size=args.hidden, num_layers=args.layers, z_dim=args.z_dim,
        option_lengths=OptionLengths(12, 16), estimator="reinforce",
    ))
    q, pi, eta = q.to(device), pi.to(device), eta.to(device)
    batch = make_batch(args.batch, *args.lengths, args.state_dim, device)
    steps = int(batch.get(("collector", "mask")).sum())
    print(
        f"device={device} threads={torch.get_num_threads()} sizes={args.layers}x{args.hidden} "
        f"z={args.z_dim} state={args.state_dim} batch={args.batch} lengths={tuple(args.lengths)} "
        f"valid timesteps/batch={steps} repeats={args.repeats} (median) "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')} cpu_load_1min={os.getloadavg()[0]:.1f}"
    )
    hidden, layers, z_dim = args.exact_sizes
    lengths = option_lengths_from_data({"num_transitions": steps, "num_trajectories": args.batch})
    small = TVIModelConfig(args.state_dim, args.state_dim, hidden_size=hidden, num_layers=layers, z_dim=z_dim,
                           action_rms=0.05, option_lengths=lengths)  # the lengths the recipe derives for this data
    primitives = dataclasses.replace(small, segment_model="primitives")
    posterior, _, eta_exact = make_tvi_modules(primitives)
    amortised, _, eta_amortised = make_tvi_modules(dataclasses.replace(small, segment_model="amortised"))
    q_small, pi_small, eta_small = make_tvi_modules(dataclasses.replace(small, estimator="reinforce"))
    rates = {}
    bounds = f"lengths ({small.option_lengths.min}, {small.option_lengths.max})"
    for name, loss in (
        (f"exact_update [primitives: {primitives.num_primitives} types, degree {primitives.degree}, {bounds}]",
         SegmentalTVILoss(posterior.to(device), eta_exact.to(device))),
        (f"exact_amortised_update [{layers}x{hidden}, z {z_dim}, {bounds}]",
         SegmentalTVILoss(amortised.to(device), eta_amortised.to(device))),
        (f"reinforce_joint_update [{layers}x{hidden}, z {z_dim}]",
         TVILoss(q_small.to(device), pi_small.to(device), eta_small.to(device))),
    ):
        times = time_updates(loss, batch, args.repeats, args.warmup)
        median = statistics.median(times)
        rates[name.split(" ")[0]] = steps / median
        print(f"{name} [fp32]: {steps / median:,.0f} timesteps/s (median {median * 1e3:.0f} ms/update, "
              f"min {min(times) * 1e3:.0f} ms, max {max(times) * 1e3:.0f} ms)")
    print(f"exact_amortised / reinforce at the same sizes: "
          f"{rates['exact_amortised_update'] / rates['reinforce_joint_update']:.2f}x")
    print(f"exact (primitives) / reinforce at the same sizes: "
          f"{rates['exact_update'] / rates['reinforce_joint_update']:.2f}x")
    q.epsilon = 0.3
    precisions = ["fp32", "bf16"] if args.precision == "both" else [args.precision]
    for precision in precisions:
        dtype = torch.bfloat16 if precision == "bf16" else None
        losses = (
            ("tvi_joint_update", TVILoss(q, pi, eta, autocast_dtype=dtype, num_samples=args.num_samples,
                                          baseline="leave_one_out" if args.num_samples > 1 else "running")),
            ("skill_vae_update", SkillVAELoss(q, pi, autocast_dtype=dtype)),
        )
        for name, loss in losses:
            times = time_updates(loss, batch, args.repeats, args.warmup)
            median = statistics.median(times)
            print(
                f"{name} [{precision}]: {steps / median:,.0f} timesteps/s (median {median * 1e3:.0f} "
                f"ms/update, min {min(times) * 1e3:.0f} ms, max {max(times) * 1e3:.0f} ms)"
            )


if __name__ == "__main__":
    main()
