"""Cost of one run's black-box fit (PGPE, REPS, RWR) in a batch of runs (flat ship small).

    python benchmarks/black_box_fit.py [--runs 100] [--envs 5] [--stored 20] [--backlog 40]

Flat ship small fits every 20 episodes per run on E = 5 elements, so the runs fit at
different cycles, a few at a time. This stores ``--stored`` episodes in every run (run 0
holds ``--backlog`` more, which grows the shared buffer capacity), then times ``fit`` of
run 1 alone (median of ``--repeats``; the agent is restored before each repeat).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as ship_recipe  # noqa: E402
from fit_timing import median_fit_ms  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch.rng import RunRNG  # noqa: E402


def filled_agent(setting: str, runs: int, envs: int, stored: int, backlog: int):
    """The flat recipe's agent (d = 200), with ``stored`` episodes per run and ``backlog`` more in run 0."""
    env = ShipSteering(small=True, batch_size=[runs, envs], seed=0)
    graph = ship_recipe.flat_graph(env, runs, SimpleNamespace(setting=setting))
    agent = graph.block(setting.lower()).agent
    agent.setup(3, 1, envs, RunRNG(torch.arange(runs)))
    gen = torch.Generator().manual_seed(0)
    obs = torch.zeros(runs, envs, 3)
    for k in range((stored + backlog + envs - 1) // envs):
        mask = torch.ones(runs, envs, dtype=torch.bool)
        if k * envs >= stored:
            mask[1:] = False  # only run 0 keeps storing: a backlog that grows the capacity
        agent.start_episode(obs, mask)
        agent.store(TensorDict(reward=-torch.rand(runs, envs, generator=gen), last=mask,
                               batch_size=[runs, envs]), mask)
    return agent


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--envs", type=int, default=5)
    p.add_argument("--stored", type=int, default=20)
    p.add_argument("--backlog", type=int, default=40)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    fit_mask = torch.zeros(args.runs, dtype=torch.bool)
    fit_mask[1] = True
    print(f"torch {torch.__version__}, {args.threads} thread(s); R x E = {args.runs} x {args.envs}, "
          f"{args.stored} stored episodes per run (+{args.backlog} in run 0)")
    for kind in ("PGPE", "REPS", "RWR"):
        agent = filled_agent(kind, args.runs, args.envs, args.stored, args.backlog)
        ms = median_fit_ms(agent, fit_mask, args.repeats)
        print(f"{kind:5s} d = {agent.distribution.dim}, capacity {agent.state['_buf_j'].shape[1]}: one run's fit "
              f"{ms:.2f} ms (median of {args.repeats})")


if __name__ == "__main__":
    main()
