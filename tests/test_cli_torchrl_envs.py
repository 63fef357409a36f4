"""A graph with a learning block on the TorchRL envs a user already has: GymEnv, SerialEnv,
ParallelEnv, TransformedEnv, and as the policy of TorchRL's Collector. The runner reads the
env's optional attributes (``gamma``) without TorchRL's batched-env ``__getattr__``, which
answers a missing one with a RecursionError."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, ParallelEnv, SerialEnv, StepCounter, TransformedEnv

from envs import ShipSteering
from hcgl_torch import ControlGraph, LearningBlock, Runner
from hcgl_torch.agents import PGPE, AdaptiveStep, DeterministicPolicy, GaussianDiagonalDistribution
from hcgl_torch.env_attrs import env_attribute, env_dtype


def pendulum() -> GymEnv:
    return GymEnv("Pendulum-v1")


def pgpe_graph(env=None) -> ControlGraph:  # noqa: ANN001
    policy = DeterministicPolicy(3)
    agent = PGPE(policy, GaussianDiagonalDistribution(mu=torch.zeros(policy.n_params), sigma=0.5),
                 AdaptiveStep(0.1), runs=1, gamma=0.99)
    return ControlGraph([LearningBlock("pgpe", agent, in_keys=["observation"], out_key="action", reward_key="reward",
                                       episodes_per_fit=2)], env=env)


def learn_and_evaluate(env) -> tuple[torch.Tensor, torch.Tensor, int]:  # noqa: ANN001
    graph = pgpe_graph(env)  # built against the env: its keys and dtype are read without __getattr__
    runner = Runner(env, graph, seed=0)
    learned, evaluated = runner.learn(2), runner.evaluate(1)
    assert runner.gamma == 1.0  # Pendulum has no gamma: the default, not a RecursionError
    return learned.J, evaluated.J, int(graph.block("pgpe").n_fits.sum())


@pytest.mark.parametrize("make", [pendulum, lambda: TransformedEnv(pendulum(), StepCounter())],
                         ids=["GymEnv", "TransformedEnv"])
def test_a_learning_graph_runs_on_one_torchrl_env(make):
    env = make()
    j, j_eval, fits = learn_and_evaluate(env)
    assert j.shape == (1,) and j_eval.shape == (1,) and fits == 1  # 2 episodes, one fit
    assert -2000 < float(j) < 0 and -2000 < float(j_eval) < 0  # Pendulum's 200 steps, each cost in [-16.3, 0]
    env.close()


def test_a_learning_graph_runs_on_serial_and_parallel_envs_alike():
    serial = SerialEnv(2, pendulum)
    parallel = ParallelEnv(2, pendulum, mp_start_method="fork")  # fork: the workers start in ~1 s
    try:
        got = [learn_and_evaluate(env) for env in (serial, parallel)]
    finally:
        serial.close()
        parallel.close()
    (j_s, e_s, fits_s), (j_p, e_p, fits_p) = got
    assert fits_s == fits_p == 1  # 2 elements x 2 episodes per run... one fit per 2 ended episodes
    torch.testing.assert_close(j_s, j_p)
    torch.testing.assert_close(e_s, e_p)


def test_a_learning_graph_is_the_policy_of_a_torchrl_collector():
    """As a policy the graph acts (documented: learning is the Runner's); the collector adds the
    InitTracker whose ``is_init`` tells the graph where episodes start."""
    env = pendulum()
    graph = pgpe_graph(env)
    collector = Collector(env, policy=graph, frames_per_batch=200, total_frames=800,
                          auto_register_policy_transforms=True)
    batches = list(collector)
    collector.shutdown()
    assert [b.batch_size for b in batches] == [torch.Size([200])] * 4
    actions = torch.cat([b["action"] for b in batches])
    assert actions.shape == (800, 1) and bool(torch.isfinite(actions).all())
    starts = torch.cat([b["is_init"] for b in batches]).reshape(-1)
    assert starts.nonzero().reshape(-1).tolist() == [0, 200, 400, 600]  # Pendulum's 200-step episodes
    # PGPE draws the policy parameters per episode: the gain differs between episodes
    obs = torch.cat([b["observation"] for b in batches])
    gains = [torch.linalg.lstsq(obs[i:i + 200].double(), actions[i:i + 200].double()).solution
             for i in range(0, 800, 200)]
    assert not torch.allclose(gains[0], gains[1])


def test_env_attribute_never_calls_getattr():
    serial = SerialEnv(2, pendulum)
    with pytest.raises(RecursionError):  # what made the runner die
        getattr(serial, "gamma", 1.0)
    assert env_attribute(serial, "gamma", 1.0) == 1.0
    ship = ShipSteering(batch_size=[2, 3])
    assert env_attribute(ship, "gamma") == 0.99 and env_attribute(ship, "horizon") == 5000
    assert env_attribute(TransformedEnv(ship, StepCounter()), "gamma") == 0.99  # from the env it transforms
    assert env_attribute(ship, "rng") is ship.rng and env_attribute(ship, "nothing", "x") == "x"
    assert env_dtype(serial) == torch.float32 and env_dtype(ShipSteering(batch_size=[1], dtype=torch.float64)) == \
        torch.float64
