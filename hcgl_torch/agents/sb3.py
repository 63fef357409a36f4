"""Stable-Baselines3 models as agents of a learning block, driven by the graph's own loop.

No ``learn()``, no threads, no SB3 env stepping: one SB3 model per run is built on a
:class:`~hcgl_torch.agents.deep_common.PlaceholderEnv` that only declares the block's induced
spaces; the block's calls map onto SB3 as follows.

=============== ==================================================================================
protocol        SB3
=============== ==================================================================================
``act``         SAC/TD3: ``_sample_action`` (warm-up uniform before ``learning_starts``, then
                ``predict``; TD3 adds its action noise); DQN: per-element epsilon-greedy with
                SB3's ``exploration_rate``; PPO: ``policy(obs)`` (clipped to the bounds).
                gSDE (``use_sde``): new exploration matrices at the first step after a fit
                and every ``sde_sample_freq`` steps, as ``collect_rollouts`` draws them.
                ``deterministic=True``: ``predict(obs, deterministic=True)``.
``store``       off-policy: rows appended to the run's :class:`SemiMarkovReplayBuffer`;
                ``num_timesteps``, ``_current_progress_remaining`` and ``_on_step`` (DQN target
                updates, exploration schedule) advance per stored transition.
                PPO: the transitions (and the sampled, unclipped actions) are kept until the fit.
``fit``         off-policy: ``train(gradient_steps, batch_size)`` once ``num_timesteps >
                learning_starts``, replay indices from the buffer's own generator; PPO: GAE
                (below) into a ``RolloutBuffer``, then ``train()``.
=============== ==================================================================================

Semi-Markov discount. A transition whose action was held ``k = duration`` env steps is
discounted by ``gamma**k``. SAC, TD3 and DQN of SB3 2.9 take the per-sample
``ReplayBufferSamples.discounts`` in their TD targets (``r + (1 - done) * discounts * Q'``,
the n-step support); :class:`SemiMarkovReplayBuffer` stores ``gamma**k`` per transition and
returns it there. PPO's advantages are semi-Markov GAE, computed by
:func:`~hcgl_torch.agents.sb3_ppo.ppo_batch` (SB3's ``compute_returns_and_advantage`` when every
``k = 1``).
"""

from __future__ import annotations

import copy
import os
from typing import Any

import numpy as np
import torch
from stable_baselines3 import DQN, PPO, SAC, TD3
from stable_baselines3.common.logger import KVWriter, Logger, TensorBoardOutputFormat
from stable_baselines3.common.noise import NormalActionNoise, VectorizedActionNoise
from tensordict import TensorDict
from torch import Tensor

from hcgl_torch.agents.deep_common import (
    DeepAgent,
    EmittedActions,
    PlaceholderEnv,
    action_space,
    check_algorithm,
    observation_space,
    run_rows,
)
from hcgl_torch.agents.sb3_buffers import SemiMarkovReplayBuffer, _TagPrefix, store_replay
from hcgl_torch.agents.sb3_model import (
    load_model_state,
    load_sde_state,
    model_state,
    off_policy_action,
    prepare_model,
    sde_state,
)
from hcgl_torch.agents.sb3_ppo import ppo_action, ppo_batch, rollout_buffer

ALGORITHMS = {"SAC": SAC, "TD3": TD3, "DQN": DQN, "PPO": PPO}
OFF_POLICY = ("SAC", "TD3", "DQN")


class SB3Agent(DeepAgent):
    """An SB3 SAC / TD3 / DQN / PPO model per run, as an agent of a learning block.

    Parameters
    ----------
    algo:
        ``"SAC"``, ``"TD3"``, ``"DQN"`` or ``"PPO"``.
    runs, gamma:
        R runs; the agent's discount (SB3's ``gamma``).
    action_low, action_high, action_dim:
        bounds of the continuous action (SAC/TD3/PPO); tanh-squashed policies map onto them.
    n_actions:
        DQN (or discrete PPO): number of actions; the block's action is the index
        (``[R, E, 1]`` of ``action_dtype``, float32 by default).
    learning_starts, batch_size:
        SB3's (``None``: the algorithm's default). Before ``learning_starts`` stored
        transitions SAC/TD3/DQN act uniformly at random and do not train.
    gradient_steps:
        off-policy gradient steps per fit; ``-1``: one per transition stored since the last
        fit (SB3's meaning of -1; with ``steps_per_fit=1`` that is SB3's default).
    seed:
        mixed into each run's model seed (the block's run seeds come first).
    tensorboard_log:
        folder for SB3's logger (tags ``<name>/train/...``; ``<name>/run_007/train/...`` with
        several runs), written every ``log_interval`` stored transitions.
    name:
        tag prefix (default ``sb3_<algo>``); use the block's name.
    total_timesteps:
        horizon of SB3's schedules: ``_current_progress_remaining = 1 - num_timesteps /
        total_timesteps`` (clipped at 0) drives learning-rate / clip-range schedules and DQN's
        exploration schedule.
    policy:
        SB3 policy (``"MlpPolicy"``).
    device:
        torch device of the models (``"cpu"``).
    save_replay_buffer:
        include the replay buffers in ``state_dict()``.
    algo_kwargs:
        passed to the SB3 constructor (``learning_rate``, ``buffer_size``, ``policy_kwargs``,
        ``action_noise``, ``n_epochs``, ...). TD3 gets ``NormalActionNoise(0, 0.1)`` (in the
        scaled [-1, 1] action space) unless ``action_noise`` is given.
    """

    def __init__(
        self,
        algo: str,
        runs: int = 1,
        gamma: float = 0.99,
        action_low=None,  # noqa: ANN001
        action_high=None,  # noqa: ANN001
        n_actions: int | None = None,
        learning_starts: int | None = None,
        gradient_steps: int = -1,
        batch_size: int | None = None,
        seed: int = 0,
        tensorboard_log: str | os.PathLike | None = None,
        name: str | None = None,
        action_dim: int | None = None,
        total_timesteps: int = 100_000,
        log_interval: int = 1000,
        policy: str | type = "MlpPolicy",
        device: str | torch.device = "cpu",
        save_replay_buffer: bool = False,
        action_dtype: torch.dtype = torch.float32,
        **algo_kwargs: Any,
    ) -> None:
        algo = check_algorithm("SB3Agent", algo, ALGORITHMS, n_actions, continuous=("SAC", "TD3"))
        super().__init__(
            runs=runs,
            gamma=gamma,
            seed=seed,
            name=name or f"sb3_{algo.lower()}",
            action_low=action_low,
            action_high=action_high,
            action_dim=action_dim,
            n_actions=n_actions,
            device=device,
            save_replay_buffer=save_replay_buffer,
            action_dtype=action_dtype,
        )
        self.algo = algo
        self.off_policy = algo in OFF_POLICY
        self.learning_starts = learning_starts
        self.gradient_steps = int(gradient_steps)
        self.batch_size = batch_size
        self.tensorboard_log = None if tensorboard_log is None else str(tensorboard_log)
        self.total_timesteps = int(total_timesteps)
        self.log_interval = int(log_interval)
        self.sb3_policy = policy
        self.algo_kwargs = dict(algo_kwargs)
        self._tb: TensorBoardOutputFormat | None = None
        self._rollouts: list[list[dict[str, Tensor]]] = []
        self._last_dump: list[int] = []
        self._sde_steps: list[int] = []  # per run: acting steps since its gSDE noise was last drawn

    # ------------------------------------------------------------------ set-up
    def setup(self, obs_dim: int, action_dim: int, envs: int, rng) -> None:  # noqa: ANN001
        if not self.built:
            self.obs_space = observation_space(obs_dim)
            self.act_space = action_space(self.low, self.high, self.n_actions)
            if self.tensorboard_log is not None and self._tb is None:
                os.makedirs(self.tensorboard_log, exist_ok=True)
                self._tb = TensorBoardOutputFormat(self.tensorboard_log)
            self._last_dump = [0] * self.runs
            self._sde_steps = [0] * self.runs
            self._rollouts = [[] for _ in range(self.runs)]
            self.emitted = EmittedActions(self.runs, envs)
        super().setup(obs_dim, action_dim, envs, rng)

    def _build(self, r: int):  # noqa: ANN202
        # a copy per run: SB3 mutates policy_kwargs, and each run needs its own action noise
        kwargs = {k: _copy(v) for k, v in self.algo_kwargs.items()}
        if self.batch_size is not None:
            kwargs["batch_size"] = self.batch_size
        if self.off_policy:
            if self.learning_starts is not None:
                kwargs["learning_starts"] = self.learning_starts
            kwargs["gradient_steps"] = self.gradient_steps
            if kwargs.get("optimize_memory_usage"):
                raise ValueError("SB3Agent: optimize_memory_usage is not supported")
            kwargs["replay_buffer_class"] = SemiMarkovReplayBuffer
            kwargs["replay_buffer_kwargs"] = {"gamma": self.gamma, "seed": self.seeds[r],
                                              **kwargs.get("replay_buffer_kwargs", {})}
            if self.algo == "TD3" and "action_noise" not in kwargs:
                kwargs["action_noise"] = NormalActionNoise(
                    np.zeros(self.action_dim), 0.1 * np.ones(self.action_dim)
                )
        elif "n_steps" not in kwargs:
            # rollouts are the block's (fit schedule); n_steps only sizes SB3's unused initial buffer
            kwargs["n_steps"] = kwargs.setdefault("batch_size", 64)
        # spaces of its own per run: SB3 seeds and samples the model's action space
        env = PlaceholderEnv(copy.deepcopy(self.obs_space), copy.deepcopy(self.act_space))
        model = ALGORITHMS[self.algo](
            self.sb3_policy, env, gamma=self.gamma, seed=self.seeds[r], device=self.device, verbose=0, **kwargs
        )
        outputs: list[KVWriter] = []
        if self._tb is not None:
            prefix = f"{self.name}/" if self.runs == 1 else f"{self.name}/run_{r:03d}/"
            outputs.append(_TagPrefix(self._tb, prefix))
        prepare_model(model, self.algo, self.envs, self.total_timesteps, Logger(self.tensorboard_log, outputs))
        return model

    # ------------------------------------------------------------------ protocol
    def start_episode(self, obs: Tensor, mask: Tensor) -> None:
        if not self.built:
            return
        self.emitted.mark(mask)
        if self.off_policy and not self.deterministic:
            for r in range(self.runs):
                noise = getattr(self.models[r], "action_noise", None)
                m = mask[r].cpu()
                if noise is not None and bool(m.any()):
                    if isinstance(noise, VectorizedActionNoise):
                        noise.reset(indices=torch.nonzero(m).flatten().tolist())
                    else:
                        noise.reset()

    def act(self, obs: Tensor, mask: Tensor | None = None) -> Tensor:
        use = self._act_mask(obs, mask)
        use_np = use.numpy()
        r_, e = obs.shape[:2]
        obs_np = obs.detach().to("cpu", torch.float32).numpy()
        out = np.zeros((r_, e, self.action_dim), dtype=np.float32)
        ppo = self.algo == "PPO"
        raw = torch.zeros(r_, e, self.action_dim) if ppo else None
        logp = torch.zeros(r_, e) if ppo else None
        for r in range(self.runs):
            m = use_np[r]
            every = bool(m.all())  # the common case: no boolean indexing (~10 us a call)
            if not every and not m.any():
                continue
            with self.streams.use(r, numpy=self._act_draws_numpy(r)):
                a, extra = self._act_run(r, obs_np[r] if every else obs_np[r][m], use[r])
            a = np.asarray(a, dtype=np.float32).reshape(-1, self.action_dim)
            if every:
                out[r] = a
            else:
                out[r][m] = a
            if ppo:
                raw[r][use[r]] = torch.from_numpy(a) if extra is None else extra[0].reshape(-1, self.action_dim)
                if extra is not None:
                    logp[r][use[r]] = extra[1]
        if ppo:  # what the next stored transitions of these elements used
            self.emitted.record(mask, action=raw, log_prob=logp)
        return self._emit(torch.from_numpy(out), obs)

    def _act_draws_numpy(self, r: int) -> bool:
        """Whether acting draws from numpy's global generator (DQN's epsilon, action noise)."""
        if self.deterministic or self.algo == "PPO":
            return False
        return self.algo == "DQN" or getattr(self.models[r], "action_noise", None) is not None

    def _act_run(self, r: int, obs: np.ndarray, m: Tensor) -> tuple[np.ndarray, tuple[Tensor, Tensor] | None]:
        """Actions of run r for the rows ``obs`` (the elements ``m`` of its E)."""
        model = self.models[r]
        if self.deterministic:
            return model.predict(obs, deterministic=True)[0], None
        if getattr(model, "use_sde", False):
            self._resample_sde(r, obs.shape[0])
        if self.algo == "PPO":
            return ppo_action(model, self.act_space, obs)
        return off_policy_action(model, self.algo, obs, m), None

    def _resample_sde(self, r: int, n: int) -> None:
        """gSDE as SB3's ``collect_rollouts`` draws it: new exploration matrices (one per acting
        element) at the first step after a fit and every ``sde_sample_freq`` steps."""
        model, k = self.models[r], self._sde_steps[r]
        if k == 0 or (model.sde_sample_freq > 0 and k % model.sde_sample_freq == 0):
            model.policy.reset_noise(n)
        self._sde_steps[r] = k + 1

    def store(self, transition: TensorDict, mask: Tensor) -> None:
        self.emitted.mark(mask)
        for r in range(self.runs):
            if not bool(mask[r].any()):
                continue
            model = self.models[r]
            if self.off_policy:
                n = store_replay(model, transition, mask[r].cpu(), r, self.gamma, self.discrete)
            else:
                rows = run_rows(transition, mask, r)
                n = rows["reward"].shape[0]
                discount = self.gamma ** rows["duration"].double()
                m = mask[r].cpu()
                rows["raw_action"] = self.emitted.get("action", r, m)
                rows["log_prob"] = self.emitted.get("log_prob", r, m)
                rows["discount"] = discount.float()
                rows["mask"] = m.clone()
                self._rollouts[r].append(rows)
            model.num_timesteps += n
            model._update_current_progress_remaining(
                min(model.num_timesteps, self.total_timesteps), self.total_timesteps
            )
            if self.algo == "DQN":
                for _ in range(n):
                    model._on_step()
            self._since_fit[r] += n

    def fit(self, run_mask: Tensor) -> dict[str, Tensor]:
        per_run: dict[int, dict[str, float]] = {}
        for r in self._runs_to_fit(run_mask):
            # off-policy replay draws from the buffer's own generator, not numpy's global one
            with self.streams.use(r, numpy=not self.off_policy):
                d = self._fit_ppo(r) if self.algo == "PPO" else self._fit_off_policy(r)
            if d:
                per_run[r] = d
            self._since_fit[r] = 0
            self._sde_steps[r] = 0
            self._rollouts[r] = []
            self._maybe_dump(r)
        return self._diagnostics(per_run)

    # ------------------------------------------------------------------ fits
    def _train_diagnostics(self, model) -> dict[str, float]:  # noqa: ANN001
        return {
            k.split("/", 1)[1]: float(v)
            for k, v in model.logger.name_to_value.items()
            if k.startswith("train/") and np.isscalar(v)
        }

    def _fit_off_policy(self, r: int) -> dict[str, float]:
        model = self.models[r]
        if not (model.num_timesteps > 0 and model.num_timesteps > model.learning_starts):
            return {}
        steps = model.gradient_steps if model.gradient_steps >= 0 else self._since_fit[r]
        if steps <= 0 or model.replay_buffer.size() == 0:
            return {}
        model.train(gradient_steps=steps, batch_size=model.batch_size)  # act's predict() sets eval mode
        return self._train_diagnostics(model)

    def ppo_batch(self, r: int) -> dict[str, Tensor] | None:
        """Run r's on-policy batch since its last fit (see :func:`~hcgl_torch.agents.sb3_ppo.ppo_batch`)."""
        return ppo_batch(self.models[r], self._rollouts[r], self.envs)

    def _fit_ppo(self, r: int) -> dict[str, float]:
        model, batch = self.models[r], self.ppo_batch(r)
        if batch is None:
            return {}
        model.rollout_buffer = rollout_buffer(model, batch)
        model.train()
        model.policy.set_training_mode(False)
        return self._train_diagnostics(model)

    def _maybe_dump(self, r: int) -> None:
        model = self.models[r]
        if self._tb is None:
            model.logger.dump(step=model.num_timesteps)  # no outputs: just clears the values
            return
        if model.num_timesteps - self._last_dump[r] >= self.log_interval:
            model.logger.record("time/total_timesteps", model.num_timesteps)
            if self.algo == "DQN":
                model.logger.record("rollout/exploration_rate", model.exploration_rate)
            model.logger.dump(step=model.num_timesteps)
            self._last_dump[r] = model.num_timesteps

    def close(self) -> None:
        """Close the TensorBoard writer (if any)."""
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    # ------------------------------------------------------------------ state
    def _run_state(self, r: int) -> dict:
        model = self.models[r]
        state: dict[str, Any] = {**model_state(model), "last_dump": self._last_dump[r], **sde_state(model)}
        state["sde_steps"] = self._sde_steps[r]
        if self.off_policy:
            state["replay_rng"] = model.replay_buffer.rng.bit_generator.state
            if self.save_replay_buffer:
                state["replay_buffer"] = model.replay_buffer.state_dict()
        return state

    def _load_run_state(self, r: int, state: dict) -> None:
        model = self.models[r]
        load_model_state(model, state)
        self._last_dump[r] = state.get("last_dump", 0)
        self._sde_steps[r] = state.get("sde_steps", 0)
        load_sde_state(model, state)
        if "replay_buffer" in state and self.off_policy:
            model.replay_buffer.load_state_dict(state["replay_buffer"])
        if "replay_rng" in state and self.off_policy:
            model.replay_buffer.rng.bit_generator.state = state["replay_rng"]

    def _run_parameters(self, r: int) -> list[Tensor]:
        return list(self.models[r].policy.parameters())


def _copy(x):  # noqa: ANN001, ANN202
    try:
        return copy.deepcopy(x)
    except Exception:  # noqa: BLE001  (an uncopyable object is shared)
        return x

