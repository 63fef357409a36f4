"""The cost floor of a fully masked, sync-free ship-small H cycle, against the Runner's.

    python benchmarks/masked_cycle.py [--batch 100 10] [--cycles 2000] [--no-compile]

Issue 7's remaining recipe targets (ship small H at 100 runs in <= 5 min) need a cycle
several times cheaper than the Runner's at B = 100 x 10. The Runner is event driven: a
cycle asks ``bool(mask.any())`` for acts, sub-episode ends, fits and resets and runs only
the parts that fire, so it cannot be compiled as one graph. This script measures what the
other execution model would cost: one hand-written cycle of the same graph (Fig. 1 of the
paper: accumulator, GPOMDP high level, f1, f2, PGPE low level) in which every event is a
mask and every write a ``torch.where`` / ``scatter_add``, with no host sync, so
``torch.compile`` can fuse all of it into one call. Per cycle it does:

* the ship step (``envs.ship_steering.ship_transition``, 3 substeps) and a masked reset;
* the reward accumulator (episode-mode discount) and its reset at the low level's alarm;
* the high level's act on alarm (per-run counter-based normal draws, the same hash as
  ``RunRNG``), its score, and the GPOMDP per-step statistics ``sum G_k r_k``,
  ``sum G_k^2 r_k``, ``sum G_k^2``, ``sum G_k`` scattered into ``[R, K + 1, 4]`` (from which
  the per-step-baseline gradient is a few ops at fit time);
* f1 (bearing, distance), f2 (``cos``), the PGPE low level's parameter draw on alarm, its
  action and discounted return, its termination (distance, 100 steps, episode end), and
  the write of (parameter, return) into a per-run fit buffer slot (``scatter``).

A second compiled variant adds both levels' fits in the same masked form (a PGPE step with
the componentwise baseline on the low level's buffer, a GPOMDP step with the per-step
baseline from the scattered sums, each with the adaptive step size), computed for every run
at every cycle and applied where a run has its batch: an upper bound of their cost, as the
event-driven Runner fits only when a batch is full. A third keeps the toolkit's order
within the cycle exactly (store, fit, act per level) with the fits outside the compiled
code: two compiled segments split at the fit points, and each level's fit (compiled) called
only on cycles where some run's batch is full, which the host learns from one flag per
level. Logging is left out. It is not the
toolkit's semantics to the last detail (e.g. the fit-batch and evaluation bookkeeping, the
2018 estimator), so it is a cost floor for the redesign, not a drop-in engine.
Printed: µs per cycle of the Runner (real graph, after a warm-up like
``benchmarks/ops_per_cycle.py``), of the env step alone, of this cycle eagerly, compiled,
compiled with the fits every cycle, and split at the fit points.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT))

import ship_steering_small as small  # noqa: E402
from compile_floor import per_call_us  # noqa: E402  (benchmarks/ is the script's folder)

from envs import ShipSteering  # noqa: E402
from envs.ship_steering import OMEGA_MAX, ship_transition, wrap_angle  # noqa: E402
from hcgl_torch.rng import hash32  # noqa: E402
from hcgl_torch.runner import Runner  # noqa: E402

K = 100  # high-level steps per episode (its horizon)
LOW_STEPS = 100
REACH = 0.2
CAP = 32  # PGPE fit-buffer slots per run (10 episodes per fit + E that may end in one cycle)


def run_normal(seeds, counter, salt: int, idx_hash, active):  # noqa: ANN001, ANN201
    """Standard normals ``[R, n]`` from each run's (seed, counter), as ``RunRNG.normal``;
    the counter advances where ``active`` (per run)."""
    key = hash32((seeds * 0x61C88647) ^ hash32(counter + salt * 0x27D4EB2F))
    u = (hash32(key[:, None] ^ idx_hash).to(torch.float64) + 0.5) / 4294967296.0
    n = u.shape[1] // 2
    z = torch.sqrt(-2.0 * torch.log(u[:, :n])) * torch.cos(2.0 * math.pi * u[:, n:])
    return z.to(torch.float32), counter + active.to(torch.int64)


def _adaptive(grads: list, eps: float) -> list:
    """The reference's adaptive step: ``sqrt(eps) g / ||g||`` per run (``[R]`` components)."""
    norm = torch.sqrt(sum(g * g for g in grads)).clamp_min(1e-12)
    return [math.sqrt(eps) * g / norm for g in grads]


def fit_low(s: dict) -> None:
    """The low level's PGPE fit (componentwise baseline) for every run, applied where a run
    has its 10 sub-episodes (sync-free)."""
    th, J = s["buf_theta"][:, :CAP], s["buf_ret"][:, :CAP]
    w = (torch.arange(CAP)[None] < s["n_l"][:, None]).to(torch.float32)
    mu, sg = s["mu_l"][:, None], s["sigma_l"][:, None]
    grads = []
    for g in ((th - mu) / (sg * sg), (th - mu) ** 2 / sg**3 - 1.0 / sg):
        g2w = g * g * w
        b = torch.nan_to_num((J * g2w).sum(1, keepdim=True) / g2w.sum(1, keepdim=True), 0.0, 0.0, 0.0)
        grads.append((g * (J - b) * w).sum(1) / w.sum(1).clamp_min(1.0))
    d_mu, d_sg = _adaptive(grads, 5e-4)
    fit = s["n_l"] >= 10
    s["mu_l"] = torch.where(fit, s["mu_l"] + d_mu, s["mu_l"])
    s["sigma_l"] = torch.where(fit, s["sigma_l"] + d_sg, s["sigma_l"])
    s["n_l"] = torch.where(fit, 0, s["n_l"])


def fit_high(s: dict) -> None:
    """The high level's GPOMDP fit (per-step baseline, from the scattered sums) for every
    run, applied where a run has its 20 episodes; clears the sums it used (sync-free)."""
    base = torch.nan_to_num(s["S_g2r"] / s["S_g2"], 0.0, 0.0, 0.0)
    grad = (s["S_gr"] - base * s["S_g"])[:, :K].sum(1) / s["n_h"].clamp_min(1)[:, None]  # [R, 4]
    step = torch.stack(_adaptive(list(grad.unbind(1)), 10.0), 1)
    fit = s["n_h"] >= 20
    s["mu_h"] = torch.where(fit[:, None], s["mu_h"] + step[:, :2], s["mu_h"])
    s["std_h"] = torch.where(fit[:, None], s["std_h"] + step[:, 2:], s["std_h"])
    s["n_h"] = torch.where(fit, 0, s["n_h"])
    for name in ("S_gr", "S_g2r", "S_g2", "S_g"):
        s[name] = s[name].masked_fill(fit[:, None, None], 0.0)


def masked_fits(s: dict) -> None:
    """Both levels' fits for every run, applied where the run has its batch."""
    fit_low(s)
    fit_high(s)


def high_store(s: dict) -> dict:
    """The cycle up to the high level's fit: the accumulator (episode-mode discount) and the
    store of the option that ended last cycle (its per-step statistics)."""
    R, E = s["alive"].shape
    start = s["start"]
    acc = s["acc"] + s["disc"] * s["reward"]
    closing = s["alarm"] & ~start  # an option ended last cycle: its reward is acc
    k_idx = torch.where(closing, s["k"] - 1, K).clamp(0, K)
    G, r_opt = s["G"], acc[..., None]
    idx = k_idx[..., None].expand(R, E, 4)
    for name, val in (("S_gr", G * r_opt), ("S_g2r", G * G * r_opt), ("S_g2", G * G), ("S_g", G)):
        s[name] = s[name].scatter_add(1, idx, val)
    s["acc_out"] = acc
    s["due_h"] = (s["n_h"] >= 20).any()
    return s


def cycle(s: dict, c, init, fits: bool = False):  # noqa: ANN001, ANN201
    """One control cycle of every element; updates ``s``, the whole state (tensors only), in
    place and returns it.
    ``fits``: also run :func:`masked_fits` (every cycle: an upper bound of their cost)."""
    high_store(s)
    return act_and_step(s, c, init, fits)


def act_and_step(s: dict, c, init, fits: bool = False):  # noqa: ANN001, ANN201
    """The cycle after the high level's fit: both levels' acts, the env step, the low
    level's store and the masked reset."""
    R, E = s["alive"].shape
    start, alarm = s["start"], s["alarm"] | s["start"]
    G, acc = s["G"], torch.where(alarm, 0.0, s["acc_out"])
    disc = torch.where(start, 1.0, s["disc"]) * 0.99
    # high level: a Gaussian setpoint drawn on the alarm, held otherwise
    z, s["cnt_h"] = run_normal(s["seeds"], s["cnt_h"], 11, s["idx_h"], alarm.any(1))
    z = z.reshape(R, E, 2)
    mu, std = s["mu_h"][:, None], s["std_h"][:, None]
    sp_new = mu + std * z
    setpoint = torch.where(alarm[..., None], sp_new, s["setpoint"])
    g = torch.cat([z / std, (z * z - 1.0) / std], -1)  # score w.r.t. mean and std
    G = torch.where(alarm[..., None], torch.where(start[..., None], 0.0, G) + g, G)
    k = torch.where(start, 0, s["k"]) + alarm.to(torch.int64)
    # f1, f2
    x, y, th = s["state"][0], s["state"][1], s["state"][2]
    dx, dy = setpoint[..., 0] - x, setpoint[..., 1] - y
    dtheta = wrap_angle(torch.atan2(dy, dx) - th)
    low_reward = torch.cos(dtheta)
    # low level: PGPE parameter drawn on the alarm, a linear gain on the bearing error
    zl, s["cnt_l"] = run_normal(s["seeds"], s["cnt_l"], 23, s["idx_l"], alarm.any(1))
    theta_l = torch.where(alarm, s["mu_l"][:, None] + s["sigma_l"][:, None] * zl.reshape(R, E), s["theta_l"])
    ret_l = torch.where(alarm, 0.0, s["ret_l"]) + torch.where(alarm, 1.0, s["disc_l"]) * low_reward
    disc_l = torch.where(alarm, 1.0, s["disc_l"]) * 0.99
    low_steps = torch.where(alarm, 0, s["low_steps"]) + 1
    action = (theta_l * dtheta).clamp(-OMEGA_MAX, OMEGA_MAX)
    # env step, then the ends seen at the next observation
    new, alive, reward = ship_transition(s["state"], s["alive"], action, c)
    t = s["t"] + s["alive"].to(torch.int64)
    env_done = ~alive | (t >= 5000)
    ndx, ndy = setpoint[..., 0] - new[0], setpoint[..., 1] - new[1]
    low_end = (ndx * ndx + ndy * ndy <= REACH * REACH) | (low_steps >= LOW_STEPS) | env_done
    slot = (s["n_l"][:, None] + low_end.to(torch.int64).cumsum(1) - 1).clamp(max=CAP - 1)
    slot = torch.where(low_end, slot, CAP)
    s["buf_theta"] = s["buf_theta"].scatter(1, slot, theta_l)
    s["buf_ret"] = s["buf_ret"].scatter(1, slot, ret_l)
    s["n_l"] = s["n_l"] + low_end.sum(1)
    s["n_h"] = s["n_h"] + (env_done | (k >= K)).sum(1)
    s["due_l"] = (s["n_l"] >= 10).any()
    if fits:
        masked_fits(s)
    # masked reset of the ended episodes
    s["state"] = torch.where(env_done, init, new)
    s["alive"] = alive | env_done
    s["t"] = torch.where(env_done, 0, t)
    s.update(start=env_done, alarm=low_end, acc=acc, disc=disc, reward=reward, G=G, k=k, setpoint=setpoint,
             theta_l=theta_l, ret_l=ret_l, disc_l=disc_l, low_steps=low_steps)
    return s


def start_state(R: int, E: int, env: ShipSteering) -> torch.Tensor:
    """The small ship's fixed start ``[4, R, E]``, what a masked reset writes."""
    return env._init_small.reshape(4, 1, 1).expand(4, R, E).contiguous()


def initial_state(R: int, E: int, env: ShipSteering) -> dict:
    """The whole state of :func:`cycle` before the first cycle (every element starts)."""
    f32, i64 = torch.float32, torch.int64
    init = start_state(R, E, env)
    s = {
        "seeds": torch.arange(R, dtype=i64), "cnt_h": torch.zeros(R, dtype=i64), "cnt_l": torch.zeros(R, dtype=i64),
        "idx_h": hash32(torch.arange(4 * E, dtype=i64)[None] + 0x632BE5AB),
        "idx_l": hash32(torch.arange(2 * E, dtype=i64)[None] + 0x632BE5AB),
        "state": init.clone(), "alive": torch.ones(R, E, dtype=torch.bool), "t": torch.zeros(R, E, dtype=i64),
        "start": torch.ones(R, E, dtype=torch.bool), "alarm": torch.zeros(R, E, dtype=torch.bool),
        "acc": torch.zeros(R, E), "acc_out": torch.zeros(R, E), "disc": torch.ones(R, E),
        "reward": torch.zeros(R, E), "due_h": torch.zeros((), dtype=torch.bool),
        "due_l": torch.zeros((), dtype=torch.bool),
        "G": torch.zeros(R, E, 4), "k": torch.zeros(R, E, dtype=i64), "setpoint": torch.zeros(R, E, 2),
        "mu_h": torch.full((R, 2), 75.0), "std_h": torch.full((R, 2), 40.0),
        "mu_l": torch.zeros(R), "sigma_l": torch.full((R,), 1e-3),
        "theta_l": torch.zeros(R, E), "ret_l": torch.zeros(R, E), "disc_l": torch.ones(R, E),
        "low_steps": torch.zeros(R, E, dtype=i64),
        "buf_theta": torch.zeros(R, CAP + 1), "buf_ret": torch.zeros(R, CAP + 1),
        "n_l": torch.zeros(R, dtype=i64), "n_h": torch.zeros(R, dtype=i64),
        **{name: torch.zeros(R, K + 1, 4, dtype=f32) for name in ("S_gr", "S_g2r", "S_g2", "S_g")},
    }
    return s


def split_at_fits(c, init, R: int, E: int, env: ShipSteering, cycles: int) -> tuple[float, tuple[float, float]]:  # noqa: ANN001
    """The cycle in the toolkit's exact order, with the fits out of the compiled segments:
    the high level's store, its fit where a run is due, the rest of the cycle, the low
    level's fit where a run is due. Each segment and each fit is one compiled call; the
    host reads two flags per cycle. µs per cycle, and the fraction of cycles with each fit."""
    opts = {"dynamic": False, "fullgraph": True}
    seg_a, fit_h = torch.compile(high_store, **opts), torch.compile(fit_high, **opts)
    seg_b, fit_l = torch.compile(lambda s: act_and_step(s, c, init), **opts), torch.compile(fit_low, **opts)
    s = initial_state(R, E, env)
    counts = [0, 0]

    def split(s):  # noqa: ANN001, ANN202
        seg_a(s)
        if bool(s["due_h"]):
            fit_h(s)
            counts[1] += 1
        seg_b(s)
        if bool(s["due_l"]):
            fit_l(s)
            counts[0] += 1
        return s

    for _ in range(300):  # compile all four (fits are due only after the first episodes)
        split(s)
    counts[:] = [0, 0]
    us = per_call_us(split, (s,), cycles)
    return us, (counts[0] / (cycles + 50), counts[1] / (cycles + 50))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs=2, default=[100, 10], metavar=("RUNS", "ENVS"), help="R x E")
    p.add_argument("--cycles", type=int, default=2000, help="timed cycles per variant")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="also time the compiled variants (a C++ compiler is needed)")
    args = p.parse_args()
    torch.set_num_threads(1)
    R, E = args.batch
    env = ShipSteering(small=True, batch_size=[R, E], seed=0, compile_step=False)

    graph = small.hierarchical_graph(env, R, small.make_parser().parse_args([]))
    runner = Runner(env, graph, seed=0)
    runner.learn(2 * E * 10)  # past the first fits, as in ops_per_cycle.py
    c0, t0 = runner.total_cycles, time.perf_counter()
    runner.learn(E * 10)
    runner_us = (time.perf_counter() - t0) / (runner.total_cycles - c0) * 1e6

    c, init = env._c, start_state(R, E, env)

    def eager(s):  # noqa: ANN001, ANN202
        return cycle(s, c, init)

    print(f"batch [{R}, {E}], 1 thread, {args.cycles} cycles")
    print("| cycle | µs per cycle | vs Runner |\n|---|---|---|")
    print(f"| Runner (real graph, event driven) | {runner_us:.0f} | 1.00 |")
    td = env.fast_reset(torch.ones(R, E, dtype=torch.bool))
    td.set("action", torch.zeros(R, E, 1))

    env_us = per_call_us(lambda: env.fast_step(td), (), args.cycles)
    print(f"| env step alone (`fast_step`, eager), for scale | {env_us:.0f} | {runner_us / env_us:.2f}x |")
    s_eager = initial_state(R, E, env)  # the cycles update it in place
    eager_us = per_call_us(eager, (s_eager,), args.cycles)
    print(f"| masked, eager | {eager_us:.0f} | {runner_us / eager_us:.2f}x |")
    if args.compile:
        compiled = torch.compile(eager, dynamic=False, fullgraph=True)
        s = initial_state(R, E, env)
        t0 = time.perf_counter()
        compiled(s)
        print(f"(compiling took {time.perf_counter() - t0:.0f} s)")
        comp_us = per_call_us(compiled, (s,), args.cycles)
        print(f"| masked, compiled | {comp_us:.0f} | {runner_us / comp_us:.2f}x |")
        with_fits = torch.compile(lambda s: cycle(s, c, init, fits=True), dynamic=False, fullgraph=True)
        s = initial_state(R, E, env)
        fits_us = per_call_us(with_fits, (s,), args.cycles)
        print(f"| masked with both fits every cycle, compiled | {fits_us:.0f} | {runner_us / fits_us:.2f}x |")
        print(f"(the fits updated the low level of {int((s['sigma_l'] != 1e-3).sum())} and the high level of "
              f"{int((s['std_h'] != 40.0).any(1).sum())} of {R} runs)")
        split_us, fitted = split_at_fits(c, init, R, E, env, args.cycles)
        print(f"| split at the fit points (2 compiled segments, each fit compiled and run only on cycles "
              f"where a run is due; 2 host syncs) | {split_us:.0f} | {runner_us / split_us:.2f}x |")
        print(f"(low fits ran on {fitted[0]:.0%}, high fits on {fitted[1]:.0%} of the timed cycles)")
    print(f"after the {args.cycles + 50} eager cycles: {int(s_eager['n_l'].sum())} low and "
          f"{int(s_eager['n_h'].sum())} high episode ends recorded")


if __name__ == "__main__":
    main()
