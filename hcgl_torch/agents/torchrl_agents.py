"""TorchRL-loss agents (SAC, TD3, DQN, PPO) on the :class:`~hcgl_torch.agents.base.Agent` protocol.

(The module is not called ``torchrl.py`` so that it can never shadow the ``torchrl`` package.)

:class:`TorchRLAgent` builds, by algorithm:

* SAC, TD3, DQN, PPO: :class:`~hcgl_torch.agents.torchrl_batched.BatchedTorchRLAgent`, one
  set of run-stacked parameters for all R runs, trained in one call per gradient step;
* PPO with ``entropy_coeff > 0`` on a continuous action: :class:`PerRunTorchRLAgent`, one set
  of networks, loss module, optimizers and rollout per run, looped over in Python (TanhNormal's
  entropy is a Monte-Carlo estimate drawn from the global generator); every call into run r's
  modules runs inside run r's global-generator streams
  (:class:`~hcgl_torch.agents.deep_seeding.GlobalStreams`), so same seed => same numbers.
  It builds SAC and DQN per run too (``PerRunTorchRLAgent("SAC", ...)``, for comparison).

The per-run pieces:

=========== ========================================================================================
algo        pieces
=========== ========================================================================================
``"SAC"``   ``ProbabilisticActor`` (``TanhNormal`` on ``[low, high]``), two ``ValueOperator``
            Q-nets, ``SACLoss`` (TD0 value estimator), ``SoftUpdate``, a ``ReplayBuffer`` over
            ``LazyTensorStorage``; uniform random actions before ``learning_starts``.
``"DQN"``   ``QValueActor`` + ``EGreedyModule`` (annealed per stored transition), ``DQNLoss`` (TD0),
            ``SoftUpdate``, replay buffer as above.
``"PPO"``   ``ProbabilisticActor`` (``TanhNormal``, or ``Categorical`` with ``n_actions``), a
            ``ValueOperator`` critic, ``ClipPPOLoss`` with its ``GAE`` estimator; the
            transitions since the last fit, per element in time order, form the ``[E, T]``
            batch of GAE.
=========== ========================================================================================

Semi-Markov discount. Every stored transition carries ``steps_to_next_obs = duration`` (the
env steps its action was held). TorchRL's value estimators (``TD0Estimator`` used by SACLoss
and DQNLoss, ``GAE`` used by ClipPPOLoss) replace ``gamma`` by ``gamma ** steps_to_next_obs``
when that key is present: the TD target is ``r + gamma**k (1 - terminated) V'(s')`` and GAE's
trace decays by ``gamma**k * lambda``. ``("next", "terminated")`` holds *absorbing* and
``("next", "done")`` holds *last* (a sub-episode end that still bootstraps).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hcgl_torch.agents.deep_common import DeepAgent, EmittedActions, check_algorithm, clone_state, run_rows
from hcgl_torch.agents.torchrl_modules import RunModules, build_run_modules, element_sequences, replay_tensordict

ALGORITHMS = ("SAC", "TD3", "PPO", "DQN")
#: what :class:`PerRunTorchRLAgent` implements
PER_RUN_ALGORITHMS = ("SAC", "PPO", "DQN")


class TorchRLAgent(DeepAgent):
    """TorchRL-loss SAC / TD3 / DQN / PPO over R runs: ``TorchRLAgent(algo, runs=R, ...)``.

    Builds :class:`~hcgl_torch.agents.torchrl_batched.BatchedTorchRLAgent` (run-stacked
    parameters; TD3's options ``policy_delay``, ``policy_noise``, ``noise_clip``,
    ``exploration_noise``; the replay storage saved with the state by default), or
    :class:`PerRunTorchRLAgent` for a continuous PPO with ``entropy_coeff > 0``. Both take
    the options documented on :class:`PerRunTorchRLAgent`.

    Examples:
        >>> TorchRLAgent("TD3", runs=4, action_low=-2.0, action_high=2.0, hidden=(64, 64)).algo
        'TD3'
    """

    def __new__(cls, *args, **kwargs):  # noqa: ANN002, ANN003, ANN204
        if cls is TorchRLAgent:
            algo = str(args[0] if args else kwargs.get("algo", "")).upper()
            from hcgl_torch.agents.torchrl_batched import BatchedTorchRLAgent, batched_algorithm

            batched = batched_algorithm(algo, kwargs.get("n_actions"), kwargs.get("entropy_coeff", 0.0))
            cls = BatchedTorchRLAgent if batched else PerRunTorchRLAgent
        return super().__new__(cls)




class PerRunTorchRLAgent(TorchRLAgent):
    """TorchRL-loss SAC / PPO / DQN, one set of networks per run.

    Parameters
    ----------
    algo:
        ``"SAC"``, ``"PPO"`` or ``"DQN"``.
    runs, gamma:
        R runs; the discount of the value estimators.
    action_low, action_high, action_dim:
        continuous action bounds (SAC, PPO): the ``TanhNormal`` policies map onto them.
    n_actions:
        discrete actions (DQN; PPO with a categorical policy): the block's action is the
        index (``[R, E, 1]`` of ``action_dtype``).
    hidden:
        hidden layer sizes of every MLP (default 256-256 for SAC, 64-64 otherwise).
    lr:
        Adam learning rate (SAC: actor, critic and alpha).
    batch_size:
        replay batch (SAC/DQN) or PPO minibatch size.
    buffer_size:
        replay capacity (``LazyTensorStorage``).
    learning_starts:
        SAC/DQN act uniformly at random and do not train until a run stored more than this.
    gradient_steps:
        SAC/DQN updates per fit; ``-1``: one per transition stored since the last fit.
    tau:
        ``SoftUpdate`` rate of the target networks.
    alpha_init:
        SAC's initial entropy coefficient (learned, target entropy ``-action_dim``).
    n_epochs, clip_epsilon, gae_lambda, entropy_coeff, critic_coeff, max_grad_norm:
        PPO (``ClipPPOLoss`` with advantage normalisation, ``GAE``).
    eps_init, eps_end, eps_steps:
        DQN's ``EGreedyModule`` (linear annealing over ``eps_steps`` stored transitions).
    seed, name, device, save_replay_buffer, action_dtype:
        see :class:`~hcgl_torch.agents.deep_common.DeepAgent`.
    loss_kwargs:
        extra keyword arguments of the TorchRL loss constructor.
    """

    def __init__(
        self,
        algo: str,
        runs: int = 1,
        gamma: float = 0.99,
        action_low=None,  # noqa: ANN001
        action_high=None,  # noqa: ANN001
        n_actions: int | None = None,
        action_dim: int | None = None,
        hidden: tuple[int, ...] | None = None,
        lr: float = 3e-4,
        batch_size: int = 256,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        gradient_steps: int = -1,
        tau: float = 0.005,
        alpha_init: float = 1.0,
        n_epochs: int = 10,
        clip_epsilon: float = 0.2,
        gae_lambda: float = 0.95,
        entropy_coeff: float = 0.0,
        critic_coeff: float = 0.5,
        max_grad_norm: float = 0.5,
        eps_init: float = 1.0,
        eps_end: float = 0.05,
        eps_steps: int = 10_000,
        seed: int = 0,
        name: str | None = None,
        device: str | torch.device = "cpu",
        save_replay_buffer: bool = False,
        action_dtype: torch.dtype = torch.float32,
        loss_kwargs: dict[str, Any] | None = None,
    ) -> None:
        algo = check_algorithm("TorchRLAgent", algo, ALGORITHMS, n_actions, continuous=("SAC", "TD3"))
        if algo not in PER_RUN_ALGORITHMS:
            raise ValueError(f"PerRunTorchRLAgent: algo must be one of {list(PER_RUN_ALGORITHMS)} (TD3: TorchRLAgent)")
        super().__init__(
            runs=runs,
            gamma=gamma,
            seed=seed,
            name=name or f"torchrl_{algo.lower()}",
            action_low=action_low,
            action_high=action_high,
            action_dim=action_dim,
            n_actions=n_actions,
            device=device,
            save_replay_buffer=save_replay_buffer,
            action_dtype=action_dtype,
        )
        self.algo = algo
        self.hidden = tuple(hidden) if hidden is not None else ((256, 256) if algo == "SAC" else (64, 64))
        self.lr, self.batch_size, self.buffer_size = float(lr), int(batch_size), int(buffer_size)
        self.learning_starts, self.gradient_steps, self.tau = (
            int(learning_starts),
            int(gradient_steps),
            float(tau),
        )
        self.alpha_init = float(alpha_init)
        self.n_epochs, self.clip_epsilon, self.gae_lambda = (
            int(n_epochs),
            float(clip_epsilon),
            float(gae_lambda),
        )
        self.entropy_coeff, self.critic_coeff, self.max_grad_norm = (
            float(entropy_coeff),
            float(critic_coeff),
            float(max_grad_norm),
        )
        self.eps_init, self.eps_end, self.eps_steps = float(eps_init), float(eps_end), int(eps_steps)
        self.loss_kwargs = dict(loss_kwargs or {})
        self.num_timesteps: list[int] = []
        self.n_updates: list[int] = []
        self._rollouts: list[list[tuple[TensorDict, Tensor]]] = []

    # ------------------------------------------------------------------ set-up
    def setup(self, obs_dim: int, action_dim: int, envs: int, rng) -> None:  # noqa: ANN001
        if not self.built:
            self.num_timesteps = [0] * self.runs
            self.n_updates = [0] * self.runs
            self._rollouts = [[] for _ in range(self.runs)]
            self.emitted = EmittedActions(self.runs, envs)
        super().setup(obs_dim, action_dim, envs, rng)

    def _build(self, r: int) -> RunModules:
        return build_run_modules(
            self.algo,
            self.obs_dim,
            self.action_dim,
            self.n_actions,
            self.low,
            self.high,
            hidden=self.hidden,
            device=self.device,
            gamma=self.gamma,
            lr=self.lr,
            batch_size=self.batch_size,
            buffer_size=self.buffer_size,
            tau=self.tau,
            alpha_init=self.alpha_init,
            clip_epsilon=self.clip_epsilon,
            gae_lambda=self.gae_lambda,
            entropy_coeff=self.entropy_coeff,
            critic_coeff=self.critic_coeff,
            eps_init=self.eps_init,
            eps_end=self.eps_end,
            eps_steps=self.eps_steps,
            loss_kwargs=self.loss_kwargs,
        )

    # ------------------------------------------------------------------ protocol
    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        if self.built:
            self.emitted.mark(mask)

    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        use = self._act_mask(obs, mask)
        r_, e = obs.shape[:2]
        out = torch.zeros(r_, e, self.action_dim)
        logp = torch.zeros(r_, e)
        explore = not self.deterministic
        mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        for r in range(self.runs):
            mr = use[r]
            n = int(mr.sum())
            if n == 0:
                continue
            m = self.models[r]
            td = TensorDict(
                {"observation": obs[r][mr.to(obs.device)].detach().to(self.device, torch.float32)},
                batch_size=[n],
            )
            with self.streams.use(r, numpy=False), torch.no_grad():
                if explore and self.algo != "PPO" and self.num_timesteps[r] < self.learning_starts:
                    action = m.action_spec.rand((n,))  # warm-up: uniform over the action space
                else:
                    with set_exploration_type(mode):
                        res = (m.policy if self.algo == "DQN" else m.actor)(td)
                    action = res["action"]
                    if self.algo == "PPO" and explore:
                        logp[r][mr] = res["action_log_prob"].reshape(n).float().cpu()
            out[r][mr] = action.reshape(n, -1).float().cpu()
        if self.algo == "PPO":  # what the next stored transitions of these elements used
            self.emitted.record(mask, action=out, log_prob=logp)
        return self._emit(out, obs)

    def store(self, transition: TensorDict, mask: Tensor) -> None:
        self.emitted.mark(mask)
        for r in range(self.runs):
            mr = mask[r].cpu()
            if not bool(mr.any()):
                continue
            rows = run_rows(transition, mask, r)
            n = rows["reward"].shape[0]
            td = replay_tensordict(rows, discrete=self.discrete)
            m = self.models[r]
            if self.algo == "PPO":
                raw = self.emitted.get("action", r, mr)
                td.set("action", raw.round().long().reshape(n) if self.discrete else raw.float())
                td.set("action_log_prob", self.emitted.get("log_prob", r, mr))
                self._rollouts[r].append((td, mr.clone()))
            else:
                m.buffer.extend(td.to(self.device))
                if self.algo == "DQN":
                    m.egreedy.step(n)
            self.num_timesteps[r] += n
            self._since_fit[r] += n

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        per_run: dict[int, dict[str, float]] = {}
        for r in self._runs_to_fit(run_mask):
            with self.streams.use(r, numpy=False):
                d = self._fit_ppo(r) if self.algo == "PPO" else self._fit_off_policy(r)
            if d:
                per_run[r] = d
            self._since_fit[r] = 0
            self._rollouts[r] = []
        return self._diagnostics(per_run)

    # ------------------------------------------------------------------ fits
    def _fit_off_policy(self, r: int) -> dict[str, float]:
        m = self.models[r]
        if (
            not (self.num_timesteps[r] > 0 and self.num_timesteps[r] > self.learning_starts)
            or len(m.buffer) == 0
        ):
            return {}
        steps = self.gradient_steps if self.gradient_steps >= 0 else self._since_fit[r]
        sums: dict[str, float] = {}
        for _ in range(steps):
            batch = m.buffer.sample()
            out = m.loss(batch)
            losses = {k: v for k, v in out.items() if k.startswith("loss")}
            total = sum(losses.values())
            for opt in m.optimizers.values():
                opt.zero_grad(set_to_none=True)
            total.backward()
            for opt in m.optimizers.values():
                opt.step()
            m.updater.step()
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach().mean())
        self.n_updates[r] += steps
        return {k: v / max(steps, 1) for k, v in sums.items()}

    def advantages(self, r: int, batch: TensorDict) -> TensorDict:
        """Run r's GAE (``advantage``, ``value_target``) on an ``[E, T]`` sequence batch."""
        with torch.no_grad():
            return self.models[r].loss.value_estimator(batch)

    def _fit_ppo(self, r: int) -> dict[str, float]:
        m, rollouts = self.models[r], self._rollouts[r]
        if not rollouts:
            return {}
        seq, valid = element_sequences([td for td, _ in rollouts], [mk for _, mk in rollouts], self.envs)
        seq = self.advantages(r, seq.to(self.device))
        flat = seq[valid.to(self.device)]
        n = flat.shape[0]
        mb = max(1, min(self.batch_size, n))
        opt = m.optimizers["ppo"]
        sums: dict[str, float] = {}
        count = 0
        for _ in range(self.n_epochs):
            perm = torch.randperm(n, device=self.device)
            for start in range(0, n, mb):
                batch = flat[perm[start : start + mb]]
                out = m.loss(batch)
                total = sum(v for k, v in out.items() if k.startswith("loss"))
                opt.zero_grad(set_to_none=True)
                total.backward()
                nn.utils.clip_grad_norm_(m.loss.parameters(), self.max_grad_norm)
                opt.step()
                count += 1
                for k, v in out.items():
                    if isinstance(v, Tensor) and v.numel() == 1:
                        sums[k] = sums.get(k, 0.0) + float(v.detach())
        self.n_updates[r] += count
        return {k: v / max(count, 1) for k, v in sums.items()}

    # ------------------------------------------------------------------ state
    def _run_state(self, r: int) -> dict:
        m = self.models[r]
        state: dict[str, Any] = {
            "loss": {k: v.detach().clone() for k, v in m.loss.state_dict().items()},
            "optimizers": {k: clone_state(o.state_dict()) for k, o in m.optimizers.items()},
            "num_timesteps": self.num_timesteps[r],
            "n_updates": self.n_updates[r],
        }
        if self.algo == "DQN":
            state["egreedy"] = {k: v.clone() for k, v in m.egreedy.state_dict().items()}
        if self.algo != "PPO" and self.save_replay_buffer:
            state["replay_buffer"] = clone_state(m.buffer.state_dict())
        return state

    def _load_run_state(self, r: int, state: dict) -> None:
        m = self.models[r]
        m.loss.load_state_dict({k: v.clone() for k, v in state["loss"].items()})
        for k, o in m.optimizers.items():
            o.load_state_dict(clone_state(state["optimizers"][k]))
        self.num_timesteps[r] = state["num_timesteps"]
        self.n_updates[r] = state["n_updates"]
        if "egreedy" in state:
            m.egreedy.load_state_dict(state["egreedy"])
        if "replay_buffer" in state and self.algo != "PPO":
            m.buffer.load_state_dict(clone_state(state["replay_buffer"]))

    def _run_parameters(self, r: int) -> list[Tensor]:
        return list(self.models[r].loss.parameters())

