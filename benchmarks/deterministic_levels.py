"""Which level's exploration noise costs a ship-small hierarchy its J: a checkpoint evaluated with levels deterministic.

    python benchmarks/deterministic_levels.py FOLDER [--episodes 50] [--deterministic none low high low+high]

Rebuilds the graph of a ``recipes/ship_steering_small.py`` run folder of a hierarchical
setting (its ``config.json``), loads the folder's ``checkpoint.pt`` (parameters, replay
and random streams as saved after its last finished epoch) and evaluates ``--episodes``
episodes per run once per configuration of ``--deterministic``: the learning blocks
named there (``+``-joined) act with their mean action, the others sample as in the
recipe's stochastic evaluation. Each configuration starts from the checkpoint's state, so
``none`` repeats the recipe's own evaluation of the next epoch's start (not bit for bit:
the saved streams are those after the epoch's evaluation). Prints J and L, mean and 95%
t-interval over the runs, and the runs' range.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch import Tensor

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402
from common import env_dtype  # noqa: E402

from envs import ShipSteering  # noqa: E402
from hcgl_torch import Runner  # noqa: E402
from hcgl_torch.experiment import load_checkpoint, set_env_rng_state  # noqa: E402
from hcgl_torch.results import t_interval  # noqa: E402


def recipe_args(folder: Path) -> argparse.Namespace:
    """The recipe's parsed options of the run in ``folder``."""
    parser = small.make_parser()
    saved = json.loads((folder / "config.json").read_text())
    options = parser.saved_options(saved)  # what --resume reads back, older folders included
    if saved.get("experiment") != parser.experiment or not small.is_hierarchical(options.get("setting", "")):
        raise SystemExit(f"{folder}: not a run folder of a hierarchical ship-small setting")
    args = parser.parse_args(["--setting", options["setting"]])
    vars(args).update(options)
    return args


def evaluate(ckpt: dict, args: argparse.Namespace, deterministic: set[str], episodes: int) -> tuple[Tensor, Tensor]:
    """J and L ``[R]`` of ``episodes`` episodes per run from the checkpoint ``ckpt``, the blocks
    in ``deterministic`` acting with their means."""
    env = ShipSteering(small=True, batch_size=[args.runs, args.envs], seed=args.seed,
                       dtype=env_dtype(args, small.FLOAT64_SETTINGS), compile_step=False)
    graph = small.hierarchical_graph(env, args.runs, args)
    runner = Runner(env, graph, seed=args.seed)
    graph.load_state_dict(ckpt["graph"])
    set_env_rng_state(env, ckpt["env_rng"])
    names = {b.name for b in graph.learning_blocks}
    if deterministic - names:
        raise SystemExit(f"--deterministic: no learning block {sorted(deterministic - names)}; "
                         f"the blocks are {sorted(names)}")
    for block in graph.learning_blocks:
        block.agent.deterministic = block.name in deterministic
    stats = runner.evaluate(episodes, log=False)
    return stats.J.to(torch.float64), stats.L.to(torch.float64)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", type=Path)
    p.add_argument("--episodes", type=int, default=None, help="per run (default: the run's evaluation episodes)")
    p.add_argument("--deterministic", nargs="+", default=["none", "low", "high", "low+high"],
                   help="configurations: learning block names joined by '+', or 'none'")
    a = p.parse_args()
    torch.set_num_threads(1)
    args = recipe_args(a.folder)
    episodes = a.episodes or args.eval_episodes
    ckpt = load_checkpoint(a.folder / "checkpoint.pt")
    epoch = int(ckpt["next_epoch"]) - 1
    for which in a.deterministic:
        blocks = set() if which == "none" else set(which.split("+"))
        J, L = evaluate(ckpt, args, blocks, episodes)
        (jm, jh), (lm, lh) = t_interval(J), t_interval(L)
        print(f"epoch {epoch}, deterministic {which:9s}  J {jm:7.2f} ± {jh:4.2f}  L {lm:6.1f} ± {lh:5.1f}  "
              f"runs {J.min():.1f} … {J.max():.1f}", flush=True)


if __name__ == "__main__":
    main()
