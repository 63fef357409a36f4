"""Segway episodes under our RK4 (float32, float64) against scipy's odeint, the original's solver.

    python benchmarks/segway_integrators.py --random 400 [--seed 1]
    python benchmarks/segway_integrators.py --checkpoints RUN_OR_SHARD_FOLDER... [--per-run 4]

Each episode plays the hierarchical Segway controller of ``recipes/segway.py`` from the
initial state, ``u = |k| . [wrap(alpha - w x), alpha_dot, beta_dot]`` (clipped to +-5), for
up to 1500 steps: once with ``SegwayLinearMotion`` in each dtype (all episodes batched) and
once with ``odeint`` over each 0.01 s, u held (the original's step, alpha wrapped after it).
``--random``: controllers with random stabilising gains; ``--checkpoints``: w and k drawn from
the final high- and low-level distributions in the folders' ``checkpoint.pt`` (H_RWR_RWR or
H_REPS_RWR). Prints the falls under each and how many episodes fall, or last, alike.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.integrate import odeint
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from envs import SegwayLinearMotion  # noqa: E402
from envs.segway import IP, IR, MP, MR, R_WHEEL, G, L  # noqa: E402

T = 1500


def wrap(a: float) -> float:
    return a - 2 * math.pi * math.ceil((a - math.pi) / (2 * math.pi))


def derivatives(s: np.ndarray, _t: float, u: float) -> list[float]:
    """Reference section 2.2, float64."""
    _, al, wp, bd = s
    h1, h2, h3 = (MR + MP) * R_WHEEL**2 + IR, MP * R_WHEEL * L * math.cos(al), L**2 * MP + IP
    d, sa = h1 * h3 - h2**2, math.sin(al)
    return [-bd * R_WHEEL, wp, -(h2 * L * MP * R_WHEEL * sa * wp**2 - G * h1 * L * MP * sa + (h2 + h1) * u) / d,
            (h3 * L * MP * R_WHEEL * sa * wp**2 - G * h2 * L * MP * sa + (h3 + h2) * u) / d]


def odeint_episode(w: float, k: np.ndarray) -> tuple[float, int]:
    """(J, L) of one episode stepped with odeint."""
    s, j, disc = np.array([-1.0, -math.pi / 8, 0.0, 0.0]), 0.0, 1.0
    for t in range(T):
        u = abs(k[0]) * wrap(s[1] - w * s[0]) + abs(k[1]) * s[2] + abs(k[2]) * s[3]
        s = np.array(odeint(derivatives, s, [0.0, 0.01], (min(max(u, -5.0), 5.0),))[-1])
        s[1] = wrap(s[1])
        if abs(s[1]) > math.pi / 2 or abs(s[0]) > 2.0:
            return j - 10000.0 * disc, t + 1
        j += disc * -(10 * s[0] ** 2 + 3 * s[1] ** 2 + 0.1 * s[2] ** 2 + 0.1 * s[3] ** 2)
        disc *= 0.99
    return j, T


def rk4_episodes(w: np.ndarray, k: np.ndarray, dtype: torch.dtype) -> tuple[np.ndarray, np.ndarray]:
    """(J, L) of every episode, batched, with our env in ``dtype``."""
    n = len(w)
    env = SegwayLinearMotion(batch_size=[n], dtype=dtype)
    obs = env.reset()["observation"]
    wt, kt = torch.tensor(w, dtype=dtype), torch.tensor(k, dtype=dtype).abs()
    j, length, disc = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.int64), 1.0
    for _ in range(T):
        e = obs[:, 1] - wt * obs[:, 0]
        e = e - 2 * math.pi * torch.ceil((e - math.pi) / (2 * math.pi))
        u = (kt[:, 0] * e + kt[:, 1] * obs[:, 2] + kt[:, 2] * obs[:, 3]).unsqueeze(-1)
        alive = ~env.terminated
        out = env._step(TensorDict(action=u, batch_size=[n]))
        j += disc * out["reward"][:, 0].double() * alive
        length += alive
        disc *= 0.99
        obs = out["observation"]
    return j.numpy(), length.numpy()


def from_checkpoints(folders: list[str], per_run: int) -> tuple[np.ndarray, np.ndarray]:
    g = torch.Generator().manual_seed(0)
    ws, ks = [], []
    for folder in folders:
        state = torch.load(Path(folder) / "checkpoint.pt", weights_only=False)["graph"]
        mus = [key for key in state if key.endswith("agent.distribution.mu")]
        hi = next(key for key in mus if state[key].shape[-1] == 1)  # the high level: w
        lo = next(key for key in mus if state[key].shape[-1] == 3)  # the low level: 3 gains
        for key, out, d in ((hi, ws, 1), (lo, ks, 3)):
            mu, sigma = state[key].double(), state[key.replace(".mu", ".sigma")].double()
            z = torch.randn(mu.shape[0], per_run, d, generator=g, dtype=torch.float64)
            out.append((mu.unsqueeze(1) + sigma.unsqueeze(1) * z).reshape(-1, d))
    return torch.cat(ws)[:, 0].numpy(), torch.cat(ks).numpy()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--random", type=int, default=0, metavar="N", help="N random stabilising controllers")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--checkpoints", nargs="+", default=[], metavar="FOLDER")
    p.add_argument("--per-run", type=int, default=4, help="episodes per run of a checkpoint")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.checkpoints:
        w, k = from_checkpoints(args.checkpoints, args.per_run)
    else:
        rng = np.random.default_rng(args.seed)
        w = rng.normal(0, 0.2, args.random)
        k = np.abs(rng.normal([8, 1, 0.3], [4, 1, 0.3], (args.random, 3)))
    t0 = time.perf_counter()
    ref = [odeint_episode(w[i], k[i]) for i in range(len(w))]
    j_ref, l_ref = np.array([r[0] for r in ref]), np.array([r[1] for r in ref])
    print(f"{len(w)} episodes; odeint: {np.sum(l_ref < T)} falls, mean L {l_ref.mean():.1f}, mean J {j_ref.mean():.1f} "
          f"({time.perf_counter() - t0:.0f} s)")
    for dtype in (torch.float32, torch.float64):
        j, length = rk4_episodes(w, k, dtype)
        print(f"RK4 {str(dtype)[6:]}: {np.sum(length < T)} falls, mean L {length.mean():.1f}, mean J {j.mean():.1f}; "
              f"falls as odeint's {np.sum((length < T) == (l_ref < T))}, same length {np.sum(length == l_ref)}")


if __name__ == "__main__":
    main()
