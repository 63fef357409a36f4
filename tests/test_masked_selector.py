"""Selectors on the masked engine: every chain computed for every element, applied where
selected, against the event-driven Runner on a tiny hand-checkable graph."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import Tensor
from torchrl.data import Bounded, Composite

from envs.base import BatchedEnv
from hcgl_torch import ControlGraph, FunctionBlock, LearningBlock, SampleHold, Selector
from hcgl_torch.agents import GPOMDP, AdaptiveStep, DiagonalGaussianPolicy, Identity
from hcgl_torch.blocks.base import GraphError
from hcgl_torch.runner import Runner

HORIZON = 12


class Counter(BatchedEnv):
    """obs = steps since the reset, reward = the action, ``HORIZON`` steps, a pure step."""

    obs_dim, gamma, horizon = 1, 1.0, HORIZON

    def __init__(self, batch_size: tuple[int, int], seed: int = 0) -> None:
        super().__init__(batch_size, seed=seed, salt=0x77)
        b = self.batch_size
        self.observation_spec = Composite(observation=Bounded(0.0, float(HORIZON), shape=(*b, 1)), shape=b)
        self.action_spec = Composite(action=Bounded(-10.0, 10.0, shape=(*b, 1)), shape=b)

    def _initial_state(self, mask: Tensor | None, rng=None) -> Tensor:  # noqa: ANN001
        return torch.zeros((1, *self._elem_shape), dtype=self.dtype)

    def _step(self, td):  # noqa: ANN001, ANN202
        alive0 = self._alive
        buf, alive, reward = self._pure_transition(self._buf, alive0, td.get("action"))
        return self._commit(buf, alive, alive0, reward)

    def _pure_transition(self, buf: Tensor, alive0: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return buf + alive0.to(buf.dtype), alive0, action.to(self.dtype).clamp(-10, 10)


def gpomdp(R: int) -> GPOMDP:
    return GPOMDP(DiagonalGaussianPolicy(Identity(1), std_init=0.5), AdaptiveStep(2e-3), runs=R, gamma=1.0)


def selector_graph(env: Counter, R: int, index=None) -> ControlGraph:  # noqa: ANN001
    """Chain 0 (learner ``a``) on x in 0-2, 6-8, 12; chain 1 (``b``, after a function of x) on
    3-5, 9-11. Both have horizon 2: each chain's sub-episode lasts its 3 selected cycles (a
    start, two stores, the alarm on the third), so an episode holds two sub-episodes of each
    chain. ``latch`` keeps x where the chains' alarms fired on the previous cycle."""
    index = index or (lambda obs: torch.div(obs[..., 0], 3, rounding_mode="floor").long() % 2)
    a = LearningBlock("a", gpomdp(R), in_keys=["observation"], out_key="a_action", reward_key="reward", horizon=2,
                      episodes_per_fit=2)
    b = LearningBlock("b", gpomdp(R), in_keys=["b_in"], out_key="b_action", reward_key="reward", horizon=2,
                      episodes_per_fit=3)
    return ControlGraph([
        FunctionBlock(index, ["observation"], ["chain"], name="which"),
        Selector("mux", "chain", [[a], [FunctionBlock(lambda x: 1.0 - x, ["observation"], ["b_in"], name="neg"), b]],
                 out_key="action"),
        SampleHold("latch", [("observation",)], ["latched"], alarm_keys=[("a", "alarm"), ("b", "alarm")]),
    ], env=env)


def make(cls: type, R: int = 2, E: int = 3, **kw: object) -> Runner:
    env = Counter((R, E))
    return cls(env, selector_graph(env, R), seed=3, **kw)


def leaves(d: dict, prefix: str = "") -> dict[str, Tensor]:
    out = {}
    for k, v in d.items():
        name = f"{prefix}/{k}"
        if isinstance(v, dict):
            out.update(leaves(v, name))
        elif isinstance(v, Tensor):
            out[name] = v
    return out


def play(runner: Runner) -> list:
    """learn, evaluate, learn; after each call the graph state (held outputs, chain flags,
    step counters), the agents' statistics and the stream counters."""
    out = []
    for call in (lambda: runner.learn(7), lambda: runner.evaluate(3, log=False), lambda: runner.learn(5)):
        stats = call()
        g = runner.graph
        out.append({"J": stats.J, "L": stats.L, "episodes": stats.episodes, "busy": stats.busy_cycles,
                    **leaves(runner.state, "state"),
                    **{f"{n}/{k}": getattr(g.block(n), k).clone() for n in "ab"
                       for k in ("n_fits", "returns_sum", "returns_count", "since_fit")},
                    **{f"{n}/{k}": v.detach().clone() for n in "ab"
                       for k, v in g.block(n).agent.named_parameters()},
                    **{f"{n}/rng": g.block(n)._rng.counter.clone() for n in "ab"},
                    "cycles": torch.tensor(runner.total_cycles)})
    return out


def assert_same(a: list[dict], b: list[dict]) -> None:
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            if x[k].dtype.is_floating_point:
                torch.testing.assert_close(x[k], y[k], rtol=1e-5, atol=1e-5, msg=k)
            else:
                assert torch.equal(x[k], y[k]), (k, x[k], y[k])


def test_hand_checked_chains_on_the_runner():
    """The counts the graph is built for: per learning episode, two sub-episodes of each
    chain (a: x 0-2 and 6-8; b: 3-5 and 9-11), so 7 episodes per run give each chain 14
    ended sub-episodes. The 3 elements play rounds of 3, 3 and 1 episodes in step, so their
    sub-episodes end 3, 3, 3, 3, 1, 1 at a time: a (every 2) fits 2 + 2 + 1 times (the
    count restarts at a fit), b (every 3) 2 + 2 + 0 with 2 left over. The latch holds
    x = 12 at the end, the cycle after b's last alarm (x = 11)."""
    r = make(Runner)
    r.learn(7)
    a, b = r.graph.block("a"), r.graph.block("b")
    assert a.returns_count.tolist() == [14, 14] and b.returns_count.tolist() == [14, 14]
    assert a.n_fits.tolist() == [5, 5] and b.n_fits.tolist() == [4, 4] and b.since_fit.tolist() == [2, 2]
    assert r.state["blocks"]["latch"]["held"][("latched",)].flatten().tolist() == [12.0] * 6


@pytest.mark.parametrize("skip_idle_resets", [True, False])
def test_masked_selector_equals_runner(skip_idle_resets):
    """Eager masked cycle = Runner: J, L, episodes, cycles, every graph state entry (the chains'
    held outputs and actions, their step counters, activation flags, the alarms the latch
    saw), each chain's fits, fit counters and stored returns, parameters and streams."""
    assert_same(play(make(Runner)), play(make(Runner, compile="eager", skip_idle_resets=skip_idle_resets)))


@pytest.mark.slow
def test_masked_selector_compiled_equals_eager():
    """torch.compile'd masked cycle (dynamo, minutes: one graph per call's variant) = eager masked cycle."""
    want = play(make(Runner, compile="eager"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # an eager fallback would make this test vacuous
        got = play(make(Runner, compile="dynamo"))
    assert_same(want, got)


@pytest.mark.slow
def test_masked_selector_aot_equals_eager(tmp_path, monkeypatch):
    """The ahead-of-time compiled cycle (a package, ~1 min to build) = eager masked cycle."""
    monkeypatch.setenv("HCGL_AOT_CACHE", str(tmp_path))
    aot = make(Runner, compile="aot")
    assert_same(play(make(Runner, compile="eager")), play(aot))
    assert aot._aot.compiled >= 1


def test_masked_selector_bad_index_names_the_selector():
    env = Counter((1, 2))
    graph = selector_graph(env, 1, index=lambda obs: (obs[..., 0] >= 4).long() * 5)  # 5 from x = 4 on
    runner = Runner(env, graph, compile="eager")
    with pytest.raises(GraphError, match="selector 'mux'.*outside \\[0, 2\\)"):
        runner.learn(2)
    assert "bad_index" not in runner.state["blocks"]["mux"]  # the engine's flag left with it
