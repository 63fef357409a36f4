"""Q(lambda) on the masked engine (its fixed trace layout, the fit's row paths, a callback's
masked form) and a tiny Ghavamzadeh-like graph (Q(lambda) choosing a selector's chain of
GPOMDP learners), against the Runner and compiled."""

from __future__ import annotations

import warnings

import pytest
import torch

from hcgl_torch import ControlGraph, FunctionBlock, LearningBlock, RewardAccumulator, Selector
from hcgl_torch.agents import QLambda, q_lambda
from hcgl_torch.runner import Runner
from tests.test_masked_selector import Counter, assert_same, gpomdp, leaves

CELL = FunctionBlock(lambda obs: obs.clamp(max=12), ["observation"], ["cell"], name="cell")  # idle elements go on


def flat(cls: type, rule: str, R: int = 2, E: int = 3, **kw: object) -> Runner:
    env = Counter((R, E))
    q = QLambda(13, 3, alpha=0.3, lambda_=0.9, runs=R, gamma=0.95, epsilon=0.3, trace_rule=rule)
    graph = ControlGraph([CELL, LearningBlock("q", q, in_keys=["cell"], out_key="action", reward_key="reward",
                                              steps_per_fit=1, horizon=4)], env=env)
    return cls(env, graph, seed=1, **kw)


def outcome(runner: Runner, learn, evaluate, learn2) -> list:  # noqa: ANN001
    out = []
    for call in (learn, evaluate, learn2):
        stats = call(runner)
        q = runner.graph.block("q").agent
        out.append({"J": stats.J, "L": stats.L, "episodes": stats.episodes, "q": q.q.detach().clone(),
                    "traces": q.traces.clone(), "epsilon": q.epsilon.clone(),
                    "cycles": torch.tensor(runner.total_cycles),
                    **leaves(runner.state, "state"), "rng": runner.graph.block("q")._rng.counter.clone(),
                    "n_fits": runner.graph.block("q").n_fits.clone()})
    return out


CALLS = (lambda r: r.learn(6), lambda r: r.evaluate(2, log=False), lambda r: r.learn(5))


@pytest.mark.parametrize("rule", ["reference", "watkins"])
@pytest.mark.parametrize("rows", [(32, 256), (1, 2)], ids=["few", "every-path"])
def test_masked_q_lambda_equals_runner(rule, rows, monkeypatch):
    """Q, traces (handed back from the masked layout), J, L, cycles, streams: the same. With
    (1, 2) rows the fits of 1, 2 and more elements take each of the three row paths."""
    monkeypatch.setattr(q_lambda, "FEW_ROWS", rows[0])
    monkeypatch.setattr(q_lambda, "MORE_ROWS", rows[1])
    a, b = outcome(flat(Runner, rule), *CALLS), outcome(flat(Runner, rule, compile="eager"), *CALLS)
    assert_same(a, b)
    # (the reference rule's traces happen to be cut at every episode's last fit here; Q holds what they spread)
    assert a[-1]["q"].abs().sum() > 0 and (rule == "reference" or a[-1]["traces"].abs().sum() > 0)


class Schedule:
    """epsilon = 0.4 / (1 + episodes the run ended in this learn call), per cycle: as a Runner
    callback and in its masked form."""

    def __init__(self, agent: QLambda, runs: int) -> None:
        self.agent, self.ended = agent, torch.zeros(runs, dtype=torch.int64)

    def __call__(self, td) -> None:  # noqa: ANN001
        ended = td["done"].reshape(len(self.ended), -1) & td["hcgl", "live"].reshape(len(self.ended), -1)
        self.ended += ended.sum(-1)
        self.agent.epsilon = 0.4 / (1.0 + self.ended.double())

    def masked_state(self) -> dict:
        return {}

    def masked_step(self, hook: dict, run: dict, blocks: dict) -> None:
        blocks["q"]["agent"]["epsilon"] = 0.4 / (1.0 + run["counts"].double())


def test_a_callbacks_masked_form_runs_where_the_runner_calls_it():
    """The schedule's epsilon reaches the same actions (the reset pass of the cycle that
    counted an end included): the same numbers as the Runner with the callback."""
    def learn(r: Runner):  # noqa: ANN202
        return r.learn(6, callback=Schedule(r.graph.block("q").agent, 2))

    a, b = (outcome(r, learn, *CALLS[1:]) for r in (flat(Runner, "reference"),
                                                   flat(Runner, "reference", compile="eager")))
    assert_same(a, b)
    assert torch.equal(a[0]["epsilon"], 0.4 / (1.0 + a[0]["episodes"].double()))


def ghavamzadeh_like(cls: type, R: int = 2, E: int = 3, **kw: object) -> Runner:
    """Q(lambda) over 2 options on the cell x; option k runs chain k (a GPOMDP learner of
    horizon 2); the high level wakes on the chains' alarms and earns the option's reward."""
    env = Counter((R, E))
    alarms = [("a", "alarm"), ("b", "alarm")]
    high = LearningBlock("q", QLambda(13, 2, alpha=0.3, lambda_=0.9, runs=R, gamma=1.0, epsilon=0.3),
                         in_keys=["cell"], out_key="option", reward_key="option_reward", alarm_keys=alarms,
                         steps_per_fit=1)
    a = LearningBlock("a", gpomdp(R), in_keys=["observation"], out_key="a_action", reward_key="reward", horizon=2,
                      episodes_per_fit=2)
    b = LearningBlock("b", gpomdp(R), in_keys=["observation"], out_key="b_action", reward_key="reward", horizon=3,
                      episodes_per_fit=2)
    graph = ControlGraph([
        CELL, RewardAccumulator("option_reward", in_key="reward", reset_keys=alarms, gamma=1.0), high,
        FunctionBlock(lambda o: o[..., 0].long(), ["option"], ["chain"], name="which"),
        Selector("mux", "chain", [[a], [b]], out_key="action"),
    ], env=env)
    return cls(env, graph, seed=4, **kw)


def two_level(runner: Runner) -> list:
    out = []
    for call in CALLS:
        stats = call(runner)
        g = runner.graph
        out.append({"J": stats.J, "L": stats.L, "episodes": stats.episodes, "cycles": torch.tensor(runner.total_cycles),
                    **leaves(runner.state, "state"), "q": g.block("q").agent.q.detach().clone(),
                    **{f"{n}/{k}": getattr(g.block(n), k).clone() for n in "qab" for k in ("n_fits", "returns_count")},
                    **{f"{n}/{k}": v.detach().clone() for n in "ab" for k, v in g.block(n).agent.named_parameters()}})
    return out


def test_ghavamzadeh_like_graph_masked_equals_runner():
    a, b = two_level(ghavamzadeh_like(Runner)), two_level(ghavamzadeh_like(Runner, compile="eager"))
    assert_same(a, b)
    assert all(int(a[-1][f"{n}/n_fits"].min()) > 0 for n in "qab")  # every level learned


@pytest.mark.slow
def test_ghavamzadeh_like_graph_compiled_equals_eager():
    """torch.compile (dynamo; minutes: the cycle's nested conds, one graph per call's variant)."""
    want = two_level(ghavamzadeh_like(Runner, compile="eager"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # an eager fallback would make this test vacuous
        got = two_level(ghavamzadeh_like(Runner, compile="dynamo"))
    assert_same(want, got)


@pytest.mark.slow
def test_ghavamzadeh_like_graph_aot_equals_eager(tmp_path, monkeypatch):
    monkeypatch.setenv("HCGL_AOT_CACHE", str(tmp_path))
    aot = ghavamzadeh_like(Runner, compile="aot")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        got = two_level(aot)
    assert_same(two_level(ghavamzadeh_like(Runner, compile="eager")), got)
    assert aot._aot.compiled >= 1
