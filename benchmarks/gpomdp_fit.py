"""Cost of one run's GPOMDP fit while other runs hold long segments (ship big Ghavamzadeh).

    python benchmarks/gpomdp_fit.py [--runs 20] [--envs 50] [--long 2000] [--short 100]

The low levels of the Ghavamzadeh graph keep per-step statistics of d = 751 numbers per run
and step index of its batch (``StepSums``; before, one ``[R, T, d]`` array with T the longest
sub-episode any run had had since it was last freed, which during learning with E > 1 was
never). Runs fit at different cycles, one at a time. This fills run 0 with one ``--long``
segment still in flight and every other run with ``--envs`` closed ``--short`` segments,
then times ``fit`` of run 1 alone (median of ``--repeats``; the statistics are restored
before each repeat).
"""

from __future__ import annotations

import argparse

import torch
from fit_timing import median_fit_ms
from tensordict import TensorDict

from hcgl_torch.agents import GPOMDP, AdaptiveStep, DiagonalGaussianPolicy, Tiles
from hcgl_torch.rng import RunRNG


def filled_agent(runs: int, envs: int, long: int, short: int) -> GPOMDP:
    tiles = Tiles(3, [5, 5, 10], [0.0, 0.0, -torch.pi], [150.0, 150.0, torch.pi])
    agent = GPOMDP(DiagonalGaussianPolicy(tiles, std_init=3e-2, action_dim=1), AdaptiveStep(1e-2), runs=runs,
                   gamma=0.99)
    agent.setup(3, 1, envs, RunRNG(torch.arange(runs)))
    gen = torch.Generator().manual_seed(0)
    for t in range(long):
        mask = torch.zeros(runs, envs, dtype=torch.bool)
        mask[0, 0] = True  # run 0: one long segment, still in flight at the fit
        if t < short:
            mask[1:] = True
        obs = torch.rand(runs, envs, 3, generator=gen) * torch.tensor([150.0, 150.0, 6.0]) - torch.tensor(
            [0.0, 0.0, 3.0])
        last = torch.zeros(runs, envs, dtype=torch.bool)
        if t == short - 1:
            last[1:] = True
        agent.store(TensorDict(observation=obs, action=torch.randn(runs, envs, 1, generator=gen) * 0.03,
                               reward=-torch.rand(runs, envs, generator=gen), last=last,
                               batch_size=[runs, envs]), mask)
    return agent


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--envs", type=int, default=50)
    p.add_argument("--long", type=int, default=2000)
    p.add_argument("--short", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    agent = filled_agent(args.runs, args.envs, args.long, args.short)
    fit_mask = torch.zeros(args.runs, dtype=torch.bool)
    fit_mask[1] = True
    ms = median_fit_ms(agent, fit_mask, args.repeats)
    print(f"torch {torch.__version__}, {args.threads} thread(s); R x E = {args.runs} x {args.envs}, d = "
          f"{agent.policy.n_params}, fitting run's segments T = {args.short}")
    sums = agent.state["sums"]
    rows, dense = sums.rows_in_use, args.runs * args.long  # a dense [R, T, d] per sum: R x longest rows
    mb = sums.k * agent.policy.n_params * sums.pools[0].element_size() / 2**20
    print(f"per-step sums: {rows} rows in use, {sums.capacity} allocated ({sums.capacity * mb:.0f} MiB); "
          f"a dense array as long as the longest segment: {dense} rows ({dense * mb:.0f} MiB)")
    print(f"one run's fit: {ms:.2f} ms (median of {args.repeats})")


if __name__ == "__main__":
    main()
