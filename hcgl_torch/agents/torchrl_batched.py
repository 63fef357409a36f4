"""TorchRL SAC, TD3, DQN and PPO with one set of run-stacked parameters for all R runs
(what :class:`~hcgl_torch.agents.torchrl_agents.TorchRLAgent` builds for these algorithms).

One call evaluates the TorchRL loss of every run (:mod:`~hcgl_torch.agents.torchrl_batched_losses`
over the ``[R, ...]`` networks of :mod:`~hcgl_torch.agents.torchrl_batched_nets`), one backward
pass and one masked Adam step (:class:`~hcgl_torch.agents.torchrl_run_optim.RunAdam`) update
them. Run r's numbers do not depend on the other runs:

* every random number (replay indices, policy noise, the losses' reparameterisation and target
  smoothing, warm-up actions, epsilon-greedy, PPO's categorical draws and minibatches) is
  drawn from run r's counter-based stream (a :class:`~hcgl_torch.rng.RunRNG` derived from the
  block's run seeds and ``seed``), and only by the runs that use it;
* losses are averaged over each run's own batch and summed over runs;
* runs that do not update at a gradient step (not fitting, before ``learning_starts``, fewer
  gradient steps than others, TD3's delayed actor) keep their parameters, Adam moments, step
  counts and targets. A SAC / TD3 / DQN step that only k < R runs take is computed on a
  k-run copy of those runs (:class:`~hcgl_torch.agents.torchrl_subset.RunSubsets`), so
  unaligned fits cost k runs' work; TD3's delayed actor stays a mask.

Replay: :class:`~hcgl_torch.agents.torchrl_replay.RunReplay` (``[R, capacity, ...]``, per-run
cursors); PPO's rollouts: :mod:`~hcgl_torch.agents.torchrl_batched_ppo`. Semi-Markov
discount: the batches carry ``steps_to_next_obs = duration``, which TorchRL's TD0 and GAE
estimators turn into ``gamma ** duration``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hcgl_torch.agents.base import Agent
from hcgl_torch.agents.deep_common import EmittedActions, check_algorithm
from hcgl_torch.agents.torchrl_agents import ALGORITHMS, TorchRLAgent
from hcgl_torch.agents.torchrl_batched_losses import (
    RunLosses,
    build_dqn,
    build_ppo,
    build_sac,
    build_td3,
    step_losses,
)
from hcgl_torch.agents.torchrl_batched_ppo import RunRollouts, ppo_fit
from hcgl_torch.agents.torchrl_replay import RunReplay
from hcgl_torch.agents.torchrl_run_optim import RunAdam, soft_update
from hcgl_torch.agents.torchrl_subset import RunSubsets
from hcgl_torch.rng import RunRNG, hash32

BATCHED = ("SAC", "TD3", "DQN", "PPO")


def batched_algorithm(algo: str, n_actions: int | None = None, entropy_coeff: float = 0.0) -> bool:
    """Whether ``TorchRLAgent(algo, ...)`` is run-stacked: all but PPO with an entropy bonus on
    a continuous action (TanhNormal's entropy is a Monte-Carlo estimate from the global
    generator; that one stays per run)."""
    algo = str(algo).upper()
    return algo in BATCHED and not (algo == "PPO" and n_actions is None and float(entropy_coeff) > 0)


def agent_stream(rng: RunRNG, seed: int) -> RunRNG:
    """The agent's own streams: the block's run seeds, a salt mixing the block's and ``seed``."""
    salt = hash32(torch.tensor((rng.salt * 0x2545F491) ^ (int(seed) & 0xFFFFFFFF) ^ 0x5BD1E995, dtype=torch.int64))
    return RunRNG(rng.seeds.clone(), salt=int(salt))


class BatchedTorchRLAgent(TorchRLAgent):
    """TorchRL SAC / TD3 / DQN / PPO over R runs at once; build it as ``TorchRLAgent(algo, ...)``
    (:class:`~hcgl_torch.agents.torchrl_agents.PerRunTorchRLAgent` documents the shared options).

    :param policy_delay: TD3: one actor and target update per ``policy_delay`` critic updates.
    :param policy_noise: TD3: std of the target-smoothing noise, in units of half the action range.
    :param noise_clip: TD3: the smoothing noise is clipped to ``+-noise_clip`` (same units).
    :param exploration_noise: TD3: std of the Gaussian acting noise (same units).
    :param save_replay_buffer: keep the replay storage (used slots only) in the state, so that
        a resumed run continues exactly (default True).
    """

    def __init__(self, algo: str, runs: int = 1, gamma: float = 0.99, action_low=None, action_high=None,  # noqa: ANN001
                 n_actions: int | None = None, action_dim: int | None = None, hidden: tuple[int, ...] | None = None,
                 lr: float = 3e-4, batch_size: int = 256, buffer_size: int = 1_000_000, learning_starts: int = 100,
                 gradient_steps: int = -1, tau: float = 0.005, alpha_init: float = 1.0, policy_delay: int = 2,
                 policy_noise: float = 0.2, noise_clip: float = 0.5, exploration_noise: float = 0.1,
                 n_epochs: int = 10, clip_epsilon: float = 0.2, gae_lambda: float = 0.95, entropy_coeff: float = 0.0,
                 critic_coeff: float = 0.5, max_grad_norm: float = 0.5,
                 eps_init: float = 1.0, eps_end: float = 0.05, eps_steps: int = 10_000, seed: int = 0,
                 name: str | None = None, device: str | torch.device = "cpu", save_replay_buffer: bool = True,
                 action_dtype: torch.dtype = torch.float32, loss_kwargs: dict | None = None) -> None:
        algo = check_algorithm("TorchRLAgent", algo, ALGORITHMS, n_actions, continuous=("SAC", "TD3"))
        if not batched_algorithm(algo, n_actions, entropy_coeff):
            raise ValueError("BatchedTorchRLAgent: continuous PPO with entropy_coeff > 0 runs per run "
                             "(TorchRLAgent builds PerRunTorchRLAgent for it)")
        super().__init__(runs=runs, gamma=gamma, seed=seed, name=name or f"torchrl_{algo.lower()}",
                         action_low=action_low, action_high=action_high, action_dim=action_dim, n_actions=n_actions,
                         device=device, save_replay_buffer=save_replay_buffer, action_dtype=action_dtype)
        if int(batch_size) < 1 or int(policy_delay) < 1:
            raise ValueError(f"TorchRLAgent('{algo}'): batch_size and policy_delay must be >= 1")
        self.algo = algo
        self.hidden = tuple(hidden) if hidden is not None else ((256, 256) if algo in ("SAC", "TD3") else (64, 64))
        self.lr, self.batch_size, self.buffer_size = float(lr), int(batch_size), int(buffer_size)
        self.learning_starts, self.gradient_steps, self.tau = int(learning_starts), int(gradient_steps), float(tau)
        self.alpha_init = float(alpha_init)
        self.policy_delay, self.policy_noise = int(policy_delay), float(policy_noise)
        self.noise_clip = float(noise_clip)
        self.exploration_noise = float(exploration_noise)
        self.eps_init, self.eps_end, self.eps_steps = float(eps_init), float(eps_end), int(eps_steps)
        self.n_epochs, self.clip_epsilon, self.gae_lambda = int(n_epochs), float(clip_epsilon), float(gae_lambda)
        self.entropy_coeff, self.critic_coeff = float(entropy_coeff), float(critic_coeff)
        self.max_grad_norm = float(max_grad_norm)
        self.loss_kwargs = dict(loss_kwargs or {})
        self.nets: RunLosses | None = None

    # ------------------------------------------------------------------ set-up
    @property
    def built(self) -> bool:
        return self.nets is not None

    def setup(self, obs_dim: int, action_dim: int, envs: int, rng: RunRNG) -> None:
        if action_dim != self.action_dim:
            raise ValueError(f"TorchRLAgent: block action_dim {action_dim} != agent action_dim {self.action_dim}")
        if self.built:
            if (obs_dim, envs) != (self.obs_dim, self.envs):
                raise ValueError(f"TorchRLAgent: already set up for obs_dim={self.obs_dim}, envs={self.envs}; "
                                 f"got obs_dim={obs_dim}, envs={envs}")
            Agent.setup(self, obs_dim, action_dim, envs, rng)
            return
        Agent.setup(self, obs_dim, action_dim, envs, rng)
        self.stream = agent_stream(rng, self.seed_offset)
        self.nets = self._build_nets(self.runs, self.stream)
        if self.algo == "PPO":
            self.rollouts = RunRollouts(self.runs)
            self.emitted = EmittedActions(self.runs, envs)
        self.optim = RunAdam(self.nets.groups, self.runs, self.lr)
        self.subsets = RunSubsets(self._build_nets, self.lr, runs=self.runs)
        self.replay = None if self.algo == "PPO" else RunReplay(
            self.runs, self.buffer_size, obs_dim, self.action_dim, discrete=self.discrete, device=self.device)
        if not self.discrete:
            self.low_t = torch.as_tensor(self.low, device=self.device)
            self.high_t = torch.as_tensor(self.high, device=self.device)
            self.half_range = 0.5 * (self.high_t - self.low_t)
        zeros = torch.zeros(self.runs, dtype=torch.int64)
        self.num_timesteps, self.n_updates, self.since_fit = zeros.clone(), zeros.clone(), zeros.clone()
        if self._pending_state is not None:
            state, self._pending_state = self._pending_state, None
            self.set_extra_state(state)

    def _build_nets(self, runs: int, rng: RunRNG) -> RunLosses:
        """The algorithm's networks and TorchRL loss for ``runs`` runs, initialised from ``rng``."""
        common = {"hidden": self.hidden, "runs": runs, "device": self.device, "rng": rng,
                  "gamma": self.gamma, "loss_kwargs": self.loss_kwargs}
        if self.algo == "SAC":
            return build_sac(self.obs_dim, self.action_dim, self.low, self.high, alpha_init=self.alpha_init, **common)
        if self.algo == "TD3":
            return build_td3(self.obs_dim, self.action_dim, self.low, self.high, **common)
        if self.algo == "DQN":
            return build_dqn(self.obs_dim, self.n_actions, **common)
        return build_ppo(self.obs_dim, self.action_dim, self.n_actions, self.low, self.high,
                         gae_lambda=self.gae_lambda, clip_epsilon=self.clip_epsilon,
                         entropy_coeff=self.entropy_coeff, critic_coeff=self.critic_coeff, **common)

    def clear(self, runs: Tensor | None = None) -> None:
        which = torch.ones(self.runs, dtype=torch.bool) if runs is None else runs.reshape(self.runs).cpu()
        if self.built:
            self.since_fit = self.since_fit.masked_fill(which, 0)
            if self.algo == "PPO":
                self.rollouts.drop(which)
        elif self._pending_state is not None and "since_fit" in self._pending_state:
            # a loaded state not applied yet (the block binds on the first pass, after the clear)
            pending = dict(self._pending_state)
            pending["since_fit"] = pending["since_fit"].masked_fill(which, 0)
            self._pending_state = pending

    # ------------------------------------------------------------------ acting
    def epsilon(self) -> Tensor:
        """DQN's exploration rate per run ``[R]``: linear from ``eps_init`` to ``eps_end`` over
        ``eps_steps`` stored transitions."""
        frac = (self.num_timesteps.to(torch.float64) / max(self.eps_steps, 1)).clamp(max=1.0)
        return self.eps_init + (self.eps_end - self.eps_init) * frac

    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        if self.built and self.algo == "PPO":
            self.emitted.mark(mask)

    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        if self.algo == "PPO":
            return self._act_ppo(obs, mask)
        use = self._act_mask(obs, mask)
        active = use.any(1)
        r_, e = obs.shape[:2]
        x = obs.detach().to(self.device, torch.float32).reshape(r_, e, -1)
        explore = not self.deterministic
        warm = (self.num_timesteps < self.learning_starts) & explore
        draw = active & ~warm
        mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        if self.discrete:
            with torch.no_grad():
                out = self.nets.policy(TensorDict(observation=x, batch_size=[r_, e]))["action"].cpu()
            if explore:
                u = self.stream.uniform((r_, e), active)
                rand = self.stream.integers(self.n_actions, (r_, e), active)
                pick = (u < self.epsilon()[:, None].float()) | warm[:, None]
                out = torch.where(pick, rand, out)
            return self._emit(torch.where(use[..., None], out.reshape(r_, e, 1).float(), 0.0), obs)
        a = self.action_dim
        noise = torch.zeros(r_, e, a)
        if explore:
            noise = self.stream.normal((r_, e, a), draw)
        noise = noise.to(self.device)
        if self.algo == "TD3":
            noise = noise * (self.exploration_noise * self.half_range)
        td = TensorDict(observation=x, noise=noise, batch_size=[r_, e])
        with torch.no_grad(), set_exploration_type(mode):
            fused = self.nets.loss.fused_actor if self.algo == "SAC" else None
            if fused is not None and explore:  # the actor's draw without the log-probability it would also score
                out = fused.draw(td, self.nets.loss.actor_network_params, score=False)[0]
            elif self.algo == "SAC":
                dist = self.nets.policy.get_dist(td) if fused is None else fused.dist(
                    td, self.nets.loss.actor_network_params)
                out = dist.sample() if explore else dist.deterministic_sample
            else:
                out = self.nets.policy(td)["action"]
        if bool(warm.any()):  # before learning_starts: uniform over the action box
            u = self.stream.uniform((r_, e, a), active & warm).to(self.device)
            out = torch.where(warm.to(self.device)[:, None, None], self.low_t + u * (self.high_t - self.low_t), out)
        return self._emit(torch.where(use[..., None], out.float().cpu(), 0.0), obs)  # unused elements: 0

    def _act_ppo(self, obs: Tensor, mask: Tensor | None) -> Tensor:
        """PPO's actions; the emitting elements' action and log-probability are kept for the
        transitions they will store (:class:`~hcgl_torch.agents.deep_common.EmittedActions`)."""
        use = self._act_mask(obs, mask)
        active = use.any(1)
        r_, e = obs.shape[:2]
        x = obs.detach().to(self.device, torch.float32).reshape(r_, e, -1)
        explore = not self.deterministic
        logp = torch.zeros(r_, e)
        with torch.no_grad():
            if self.discrete:
                dist = self.nets.policy.get_dist(TensorDict(observation=x, batch_size=[r_, e]))
                if explore:  # inverse CDF on the run's own uniforms
                    u = self.stream.uniform((r_, e), active).to(self.device)
                    out = (dist.probs.cumsum(-1) < u[..., None]).sum(-1).clamp(max=self.n_actions - 1)
                    logp = dist.log_prob(out).cpu()
                else:
                    out = dist.probs.argmax(-1)
                out = out.reshape(r_, e, 1).float().cpu()
            else:
                noise = self.stream.normal((r_, e, self.action_dim), active) if explore else torch.zeros(
                    r_, e, self.action_dim)
                mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
                with set_exploration_type(mode):
                    res = self.nets.policy(TensorDict(observation=x, noise=noise.to(self.device), batch_size=[r_, e]))
                out = res["action"].float().cpu()
                if explore:
                    logp = res["action_log_prob"].float().cpu()
        out = torch.where(use[..., None], out, 0.0)
        self.emitted.record(mask, action=out, log_prob=torch.where(use, logp, 0.0))
        return self._emit(out, obs)

    def store(self, transition: TensorDict, mask: Tensor) -> None:
        mask = mask.to(torch.bool).cpu().reshape(self.runs, -1)
        if self.algo == "PPO":
            self.emitted.mark(mask)
            rows = {k: transition[k].detach().cpu() for k in ("observation", "next_observation", "absorbing", "last")}
            rows["reward"] = transition["reward"].detach().cpu().reshape(mask.shape)
            duration = transition.get("duration", None)
            rows["duration"] = torch.ones(mask.shape, dtype=torch.int64) if duration is None else duration.cpu()
            rows["action"], rows["log_prob"] = self.emitted.values["action"], self.emitted.values["log_prob"]
            self.rollouts.append({k: v.reshape(*mask.shape, *v.shape[2:]) for k, v in rows.items()}, mask)
        else:
            self.replay.extend(transition, mask)
        n = mask.sum(1)
        self.num_timesteps = self.num_timesteps + n
        self.since_fit = self.since_fit + n

    # ------------------------------------------------------------------ fitting
    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        if not self.built:
            return {}
        fitting = run_mask.reshape(self.runs).to(torch.bool).cpu()
        if self.algo == "PPO":
            out = ppo_fit(self, fitting) if bool((fitting & (self.since_fit > 0)).any()) else {}
            self.rollouts.drop(fitting)
            self.since_fit = self.since_fit.masked_fill(fitting, 0)
            return out
        ready = fitting & (self.num_timesteps > self.learning_starts) & (self.replay.size.cpu() > 0)
        steps = self.since_fit.clone()
        if self.gradient_steps >= 0:
            steps = torch.full_like(steps, self.gradient_steps)
        steps = torch.where(ready, steps, 0)
        self.since_fit = self.since_fit.masked_fill(fitting, 0)
        keys, sums = (), None  # the diagnostics' names and their per-run sums [K, R]
        for k in range(int(steps.max()) if self.runs else 0):
            active = steps > k
            keys, v = self._update(active, self.n_updates + k + 1)
            sums = (torch.zeros_like(v) if sums is None else sums) + torch.where(active, v, 0.0)
        self.n_updates = self.n_updates + steps
        out = {} if sums is None else dict(zip(keys, torch.where(
            steps > 0, sums / steps.clamp(min=1), float("nan")).float().unbind(0)))
        if self.algo == "DQN":
            out["epsilon"] = torch.where(fitting, self.epsilon(), float("nan")).float()
        return out

    def _update(self, active: Tensor, update_index: Tensor) -> tuple[tuple[str, ...], Tensor]:
        """One gradient step of the runs in ``active``; the names of its diagnostics and their
        per-run values (float64 ``[K, R]``).

        Every run's random numbers are drawn for all R (only the active runs' streams move);
        when only k < R runs are active, the step is computed on a copy of those runs'
        networks and optimiser (:class:`~hcgl_torch.agents.torchrl_subset.RunSubsets`, its
        size k rounded up to one of a few sizes, the extra runs masked), so it costs about k
        runs' work, not R."""
        r_, b, st, dev = self.runs, self.batch_size, self.stream, self.device
        batch = self.replay.batch(self.replay.sample(b, st, active), self.discrete)
        shape = (r_, b, self.action_dim)
        if self.algo == "SAC":
            noise = {"noise": st.normal(shape, active), ("next", "noise"): st.normal(shape, active)}
        elif self.algo == "TD3":
            smooth = (st.normal(shape, active) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
            noise = {"noise": torch.zeros(shape), ("next", "noise"): smooth.to(dev) * self.half_range}
        else:
            noise = {}
        rows = None if bool(active.all()) else self.subsets.rows(active)
        nets, optim, mask = self.nets, self.optim, active.to(dev)
        if rows is not None:
            rows = rows.to(dev)
            nets, optim = self.subsets.enter(self.nets, self.optim, rows)
            batch, update_index, mask = batch[rows], update_index.to(dev)[rows], mask[rows]
            noise = {k: v.to(dev)[rows] for k, v in noise.items()}
        for key, v in noise.items():
            batch.set(key, v.to(dev))
        keys, out = self._step(nets, optim, batch, update_index.to(dev), mask)
        if rows is None:
            return keys, out
        self.subsets.leave(self.nets, self.optim, rows)
        return keys, torch.zeros(len(keys), r_, dtype=out.dtype).index_copy_(1, rows.cpu(), out)

    def _step(self, nets: RunLosses, optim: RunAdam, batch: TensorDict, update_index: Tensor,
              mask: Tensor) -> tuple[tuple[str, ...], Tensor]:
        """One gradient step of the runs in ``mask`` ``[k]`` of ``nets`` (``batch`` ``[k, B]``
        with its noise set); the names of the per-run diagnostics and their values (float64
        ``[K, k]``, garbage where not ``mask``)."""
        optim.zero_grad()
        total, per_run, masks, diag = step_losses(self.algo, nets.loss, batch, update_index, self.policy_delay, mask)
        total.backward()
        optim.step(masks)
        for group, pairs in nets.targets.items():
            soft_update(pairs, self.tau, masks[group])
        values = {**per_run, **diag}
        return tuple(values), torch.stack([v.detach() for v in values.values()]).to(torch.float64).cpu()

    # ------------------------------------------------------------------ state
    def _all_params(self) -> list[tuple[Tensor, int]]:
        return [pd for group in self.nets.groups.values() for pd in group]

    def _run_parameters(self, r: int) -> list[Tensor]:
        return [p.select(dim, r) for p, dim in self._all_params()]

    def parameter_norm(self) -> Tensor:
        """Per-run norm ``[R]`` of the learned network parameters."""
        if not self.built:
            return torch.zeros(self.runs)
        sq = sum(p.detach().double().movedim(d, 0).reshape(self.runs, -1).pow(2).sum(1).cpu()
                 for p, d in self._all_params())
        return sq.sqrt().float()

    def get_extra_state(self) -> dict:
        if not self.built:
            return {"built": False} if self._pending_state is None else self._pending_state
        state = {
            "built": True, "algo": self.algo, "obs_dim": self.obs_dim, "envs": self.envs, "runs": self.runs,
            "loss": {k: v.detach().clone() for k, v in self.nets.loss.state_dict().items()},
            "optim": self.optim.state_dict(),
            "stream": self.stream.state_dict(),
            "num_timesteps": self.num_timesteps.clone(), "n_updates": self.n_updates.clone(),
            "since_fit": self.since_fit.clone(),
        }
        if self.save_replay_buffer and self.replay is not None:
            state["replay"] = self.replay.state_dict()
        return state

    def set_extra_state(self, state: dict) -> None:
        if not state.get("built", False):
            return
        if not self.built:
            self._pending_state = state  # applied by setup() once the shapes are known
            return
        if (state.get("algo"), state["obs_dim"], state.get("runs")) != (self.algo, self.obs_dim, self.runs):
            raise ValueError(f"TorchRLAgent: state of {state.get('algo')} for obs_dim={state['obs_dim']}, "
                             f"{state.get('runs')} runs; agent is {self.algo}, obs_dim={self.obs_dim}, "
                             f"{self.runs} runs")
        self.nets.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.stream.load_state_dict(state["stream"])
        self.num_timesteps, self.n_updates = state["num_timesteps"].clone(), state["n_updates"].clone()
        self.since_fit = state["since_fit"].clone()
        if "replay" in state:
            self.replay.load_state_dict(state["replay"])
