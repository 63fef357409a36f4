"""Small deep-RL adapters and hand-made transitions shared by the deep-agent tests."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict

from hcgl_torch import ControlGraph, LearningBlock
from hcgl_torch.agents.sb3 import SB3Agent
from hcgl_torch.agents.torchrl_agents import TorchRLAgent
from hcgl_torch.testing import CounterEnv

TRACK_TARGETS = (-0.25, 1.75, 0.75)  # the best action at t = 0, 1, 2 (mod 3) of TrackEnv

LOW, HIGH = -0.5, 2.0
SMALL = {"policy_kwargs": {"net_arch": [16, 16]}}


def make_agent(case: str, runs: int = 1, **kw):  # noqa: ANN201
    """Small, fast versions of every adapter (CounterEnv: reward = the action); ``kw``
    overrides the defaults."""
    cont = {"action_low": LOW, "action_high": HIGH}
    algo = case.split("-")[1].upper()
    if case.startswith("sb3"):
        base = {
            "SAC": {"learning_starts": 20, "batch_size": 16, "gradient_steps": 1, **cont},
            "TD3": {"learning_starts": 20, "batch_size": 16, "gradient_steps": 1, "policy_delay": 1, **cont},
            "DQN": {
                "n_actions": 3,
                "learning_starts": 20,
                "batch_size": 16,
                "gradient_steps": 1,
                "target_update_interval": 20,
                "exploration_fraction": 0.5,
                "total_timesteps": 300,
            },
            "PPO": {"batch_size": 16, "n_epochs": 2, **cont},
        }[algo]
        return SB3Agent(algo, runs=runs, **{**base, **copy.deepcopy(SMALL), **kw})
    base = {
        "SAC": {"learning_starts": 20, "batch_size": 16, "gradient_steps": 1, **cont},
        "TD3": {"learning_starts": 20, "batch_size": 16, "gradient_steps": 1, **cont},
        "DQN": {
            "n_actions": 3,
            "learning_starts": 20,
            "batch_size": 16,
            "gradient_steps": 1,
            "eps_steps": 200,
        },
        "PPO": {"batch_size": 16, "n_epochs": 2, **cont},
    }[algo]
    return TorchRLAgent(algo, runs=runs, **{**base, "hidden": (16, 16), **kw})


CASES = ["sb3-sac", "sb3-td3", "sb3-dqn", "sb3-ppo", "torchrl-sac", "torchrl-td3", "torchrl-dqn", "torchrl-ppo"]


def flat_graph(agent, runs: int, envs: int, horizon: int = 10):  # noqa: ANN001, ANN201
    """The counter env and a one-block graph with ``agent`` as its learning block."""
    env = CounterEnv((runs, envs), horizon=horizon)
    fit = 20 if agent.algo == "PPO" else 4
    block = LearningBlock(
        "deep", agent, ["observation"], "action", "reward", horizon=horizon, steps_per_fit=fit
    )
    return env, ControlGraph([block], env=env)


def run_params(agent, r: int) -> torch.Tensor:  # noqa: ANN001
    """Run ``r``'s network parameters, flattened into one copy."""
    return torch.cat([p.detach().reshape(-1).clone() for p in agent._run_parameters(r)])


def one_transition(obs, action, reward, next_obs, absorbing, duration, last=False) -> TensorDict:  # noqa: ANN001
    """A hand transition for one run and one element (batch [1, 1])."""
    t = lambda x, dt=torch.float32: torch.as_tensor(x, dtype=dt).reshape(1, 1, -1)  # noqa: E731
    return TensorDict(
        observation=t(obs),
        action=t(action),
        reward=torch.tensor([[float(reward)]]),
        next_observation=t(next_obs),
        absorbing=torch.tensor([[bool(absorbing)]]),
        last=torch.tensor([[bool(last)]]),
        duration=torch.tensor([[int(duration)]]),
        batch_size=(1, 1),
    )


def constant_net(params, value: float) -> None:  # noqa: ANN001
    """Zero every weight/bias of an MLP's parameters and set the output bias to ``value``
    (the net then outputs ``value`` everywhere: ReLU(0) = 0 in the hidden layers)."""
    with torch.no_grad():
        for p in params:
            p.zero_()
        params[-1].fill_(value)


def constant_td_params(td, value: float) -> None:  # noqa: ANN001
    """As :func:`constant_net` for TorchRL's functional (TensorDictParams) parameters."""
    keys = list(td.keys(True, True))
    with torch.no_grad():
        for k in keys:
            td.get(k).zero_()
        out_bias = max((k for k in keys if k[-1] == "bias"), key=lambda k: int(k[-2]))
        td.get(out_bias).fill_(value)


class TrackEnv(CounterEnv):
    """CounterEnv whose reward is ``-(a - targets[t % 3])**2`` (t: the steps since reset, the
    observation): the best action depends on the state (a small learning toy)."""

    def __init__(self, batch_size=(), horizon: int = 6, targets: tuple[float, ...] = TRACK_TARGETS) -> None:  # noqa: ANN001
        super().__init__(batch_size, horizon=horizon)
        self.targets = torch.tensor(targets)

    def _step(self, tensordict):  # noqa: ANN001, ANN202
        target = self.targets[self.t % len(self.targets)].unsqueeze(-1)
        out = super()._step(tensordict)
        out.set("reward", -(tensordict.get("action")[..., :1] - target) ** 2)
        return out
