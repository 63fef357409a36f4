"""Where a compiled PGPE fit leaves the eager numbers: one fit per run of flat ship small PGPE.

    python benchmarks/fit_rounding.py [--runs 10] [--episodes 20] [--compile aot|dynamo]

Builds ``recipes/ship_steering_small.py``'s flat PGPE setting (its env dtype, float64; E = 1), plays
``--episodes`` learning episodes (the recipe fits every 20: one fit per run, in the cycle
where that run's 20th episode ends, so most fit cycles have one fitting run) eagerly and
compiled, and prints per run the learning episodes' mean return, the eager step
``|mu_1 - mu_0|`` and the largest difference of the compiled ``mu`` and ``sigma`` from the eager
ones. A batch whose returns are all equal (every episode left the field: J = -100) has a
gradient that is rounding noise, which ``AdaptiveStep``'s guard (``lambda >= 1e-8``) turns
into a step of ~1e-5 instead of 0, and the compiled fit computes other noise than eager.
A compiled cycle that falls back to eager is an error here (the comparison would be vacuous).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402
from common import env_dtype  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch import Runner  # noqa: E402


def fit_once(mode: str, args: argparse.Namespace) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The learning episodes' mean return ``[R]`` and the agent's ``mu``, ``sigma`` after them,
    on ``Runner(compile=mode)``."""
    recipe = small.make_parser().parse_args(["--setting", "PGPE"])
    env = ShipSteering(small=True, batch_size=[args.runs, 1], seed=args.seed,
                       dtype=env_dtype(recipe, small.FLOAT64_SETTINGS))
    graph = small.flat_graph(env, args.runs, recipe)
    runner = Runner(env, graph, seed=args.seed, compile=mode)
    stats = runner.learn(args.episodes)
    (block,) = graph.learning_blocks
    assert block.n_fits.min() >= 1, "every run fits at least once"
    dist = block.agent.distribution
    return stats.J, dist.mu.detach().clone(), dist.sigma.detach().clone()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=20, help="learning episodes per run (PGPE fits every 20)")
    parser.add_argument("--compile", choices=["aot", "dynamo"], default="aot")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    j, mu0, sigma0 = fit_once("eager", args)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the compiled cycle's eager fallback
        _, mu1, sigma1 = fit_once(args.compile, args)
    step = mu0.norm(dim=1)  # mu starts at 0
    d_mu, d_sigma = (mu1 - mu0).abs().amax(1), (sigma1 - sigma0).abs().amax(1)
    print(f"{args.runs} runs, {args.episodes} learning episodes, "
          f"compile={args.compile!r} against 'eager'")
    print(f"{'run':>4} {'mean J':>10} {'|step mu|':>10} {'max|d mu|':>10} {'max|d sigma|':>12}")
    for r in range(args.runs):
        print(f"{r:>4} {j[r].item():>10.4f} {step[r].item():>10.2e} {d_mu[r].item():>10.2e} {d_sigma[r].item():>12.2e}")
    noise = j <= -100.0 + 1e-9  # J >= -100: a mean of -100 is every return -100
    print(f"runs whose returns were all -100: {int(noise.sum())}, of them differing from eager: "
          f"{int((noise & (d_mu > 0)).sum())}; other runs differing: {int((~noise & (d_mu > 0)).sum())}")


if __name__ == "__main__":
    main()
