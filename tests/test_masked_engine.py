"""The masked engine (hcgl_torch.engine) against the event-driven Runner on ship small H."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import pytest
import torch

from envs import ShipSteering
from hcgl_torch.agents import PGPE, AdaptiveStep, GaussianDiagonalDistribution
from hcgl_torch.agents.black_box import BlackBoxAgent
from hcgl_torch.agents.policies import DeterministicPolicy
from hcgl_torch.blocks import LearningBlock
from hcgl_torch.graph import ControlGraph
from hcgl_torch.runner import Runner
from tests.env_steps import ShortSegway

RECIPES = Path(__file__).resolve().parent.parent / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

import segway  # noqa: E402
import ship_steering_small as small  # noqa: E402


def ship_small_h(cls: type, R: int, E: int, estimator: str, seed: int = 5, **kw: object) -> Runner:
    """The recipe's graph, fitting the high level every 4 episodes and the low level every 3
    sub-episodes (several fits in a short test)."""
    env = ShipSteering(small=True, batch_size=[R, E], seed=seed - 5)
    args = small.make_parser().parse_args(["--gpomdp-estimator", estimator])
    graph = small.hierarchical_graph(env, R, args, high_episodes_per_fit=4)
    graph.block("low").episodes_per_fit = 3
    return cls(env, graph, seed=seed, **kw)


def learned(runner: Runner) -> list[torch.Tensor]:
    high, low = runner.graph.block("high"), runner.graph.block("low")
    return [high.agent.policy.weights, high.agent.policy.std, low.agent.distribution.mu,
            low.agent.distribution.sigma, high.n_fits, low.n_fits, high.returns_sum, low.returns_count]


def play(runner: Runner, frozen: bool) -> list:
    if frozen:  # run 0's low level acts and collects but drops its batches
        runner.graph.block("low").set_frozen(True, torch.tensor([True, False]))
    stats = [runner.learn(8), runner.evaluate(3, log=False), runner.learn(5)]
    return stats + [runner.total_cycles, runner.total_steps, runner.env.rng.counter.clone(),
                    runner.graph.block("high")._rng.counter.clone()]


@pytest.mark.parametrize("estimator,frozen,skip_idle_resets", [("2018", False, True), ("correct", True, True),
                                                              ("2018", False, False)])
def test_masked_eager_equals_runner(estimator, frozen, skip_idle_resets):
    """Same episodes, cycles, fits, random streams and J/L as the Runner, with the reset pass
    only where an element starts and on every cycle; the learned parameters and statistics
    equal up to float rounding (zero-padded sums)."""
    ref = ship_small_h(Runner, 2, 3, estimator)
    masked = ship_small_h(Runner, 2, 3, estimator, compile="eager", skip_idle_resets=skip_idle_resets)
    a, b = play(ref, frozen), play(masked, frozen)
    for sa, sb in zip(a[:3], b[:3]):
        assert torch.equal(sa.episodes, sb.episodes) and torch.equal(sa.steps, sb.steps)
        assert torch.equal(sa.busy_cycles, sb.busy_cycles)
        torch.testing.assert_close(sa.J, sb.J, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(sa.L, sb.L, rtol=0, atol=0)
    assert a[3:5] == b[3:5]
    assert torch.equal(a[5], b[5]) and torch.equal(a[6], b[6])
    assert ref.graph.block("low").n_fits.tolist() != [0, 0] and ref.graph.block("high").n_fits.min() >= 2
    if frozen:
        assert ref.graph.block("low").n_fits[0] == 0
    for x, y in zip(learned(ref), learned(masked)):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)
    assert not torch.equal(ref.graph.block("high").agent.policy.std, torch.full((2, 2), 40.0))  # it learned


# a learn call after run_epochs is a second variant: a second compile (~70 s on 2 cores)
@pytest.mark.parametrize("second", ["epochs", pytest.param("learn", marks=pytest.mark.slow)])
def test_masked_compiled_agrees_with_eager(second):
    """The compiled cycle plays the same episodes as the eager one, parameters to float
    rounding: runs at their own pace (the per-element learning mask), then a second call, of
    the same variant (which reuses the compiled cycle on the state the first call left) or a
    learn call (its own compiled cycle, on the state keys the first one was specialised on).
    Each variant compiles once: the first cycle's inputs have the later cycles' layouts and
    no aliases."""
    from torch._dynamo.utils import counters

    def play(runner: Runner) -> list:
        return [*runner.run_epochs([1, 2], 6, 3),
                *(runner.run_epochs([2, 1], 3, 2) if second == "epochs" else [runner.learn(8)])]

    eager, comp = (ship_small_h(Runner, 2, 3, "2018", compile=c) for c in ("eager", "dynamo"))
    torch._dynamo.reset()  # it keeps the counters, which earlier tests in this process may have raised
    a = play(eager)
    graphs_before = counters["stats"]["unique_graphs"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # an eager fallback would make this test vacuous
        b = play(comp)
    assert counters["stats"]["unique_graphs"] - graphs_before == (1 if second == "epochs" else 2)
    assert len(a) == len(b) == (4 if second == "epochs" else 3)
    for sa, sb in zip(a, b):
        assert torch.equal(sa.episodes, sb.episodes) and torch.equal(sa.steps, sb.steps)
    assert eager.total_cycles == comp.total_cycles
    for x, y in zip(learned(eager), learned(comp)):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4)


# skip_idle_resets=False on AOT (the reset pass without its cond, every entry written in
# place) is the ship big recipes' default: test_ship_big_h_random_starts_are_the_same runs it
@pytest.mark.parametrize("skip_idle_resets", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_masked_aot_agrees_with_eager(tmp_path, monkeypatch, skip_idle_resets):
    """The ahead-of-time compiled cycle (AOTInductor) plays the same episodes as the eager
    one, parameters to float rounding, over runs at their own pace, with the state it writes
    in place (without the reset pass's cond: every entry it changes); a second runner with other seeds loads the package
    from the disk cache instead of compiling it (the seeds are inputs, not constants). Loading
    a package leaves no extracted ``aotinductor_*`` folder in ``$TMPDIR``."""
    monkeypatch.setenv("HCGL_AOT_CACHE", str(tmp_path))
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    for attempt, seed in enumerate((5, 8)):
        eager = ship_small_h(Runner, 2, 3, "2018", seed=seed, compile="eager", skip_idle_resets=skip_idle_resets)
        a = eager.run_epochs([1, 2], 6, 3)
        aot = ship_small_h(Runner, 2, 3, "2018", seed=seed, compile="aot", skip_idle_resets=skip_idle_resets)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # a fallback would make this test vacuous
            b = aot.run_epochs([1, 2], 6, 3)
        for sa, sb in zip(a, b):
            assert torch.equal(sa.episodes, sb.episodes) and torch.equal(sa.steps, sb.steps)
            torch.testing.assert_close(sa.J, sb.J, rtol=1e-4, atol=1e-4)
        assert eager.total_cycles == aot.total_cycles
        for x, y in zip(learned(eager), learned(aot)):
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4)
        assert (aot._aot.compiled, aot._aot.loaded_from_disk) == ((1, 0) if attempt == 0 else (0, 1))
        # written in place (GPOMDP's table, PGPE's buffers; without the cond every entry the
        # cycle changes, e.g. the episode returns): not outputs of the package
        in_place = {"tab", "_buf_theta", "_buf_origin_mu", "_buf_origin_sigma"}
        assert in_place | (set() if skip_idle_resets else {"ret", "theta"}) <= set(aot._aot.kept)
        assert ("ret" in aot._aot.kept) != skip_idle_resets
    assert len(list(tmp_path.glob("cycle-*.pt2"))) == 1
    assert os.environ["TMPDIR"] == str(tmp) and not list(tmp.glob("aotinductor_*"))


def test_after_a_masked_call_the_runner_continues_identically():
    """A masked call hands every statistic back to the agents: mixing engines gives the numbers
    of the Runner alone (and a call with a per-cycle callback runs on the Runner's path)."""
    ref, mixed = ship_small_h(Runner, 2, 2, "2018"), ship_small_h(Runner, 2, 2, "2018", compile="eager")
    ref.learn(6)
    mixed.learn(6)
    seen = []
    a = ref.evaluate(2, log=False)
    b = mixed.evaluate(2, callback=lambda td: seen.append(td["observation"].shape), log=False)
    assert seen and torch.equal(a.steps, b.steps)
    torch.testing.assert_close(a.J, b.J, rtol=1e-5, atol=1e-5)
    a, b = ref.learn(6), Runner.learn(mixed, 6)
    assert torch.equal(a.steps, b.steps)
    torch.testing.assert_close(learned(ref)[3], learned(mixed)[3], rtol=1e-4, atol=1e-6)


def segway_h(cls: type, setting: str = "H_RWR_RWR", **kw: object) -> Runner:
    """Segway H_RWR_RWR (both levels RWR) or H_REPS_RWR at 2 runs x 3 envs, the high level
    unfrozen, fits every 4 (high) and 3 (low) episodes; ``rounds`` as the recipe."""
    env = ShortSegway(batch_size=[2, 3], seed=0)
    graph = segway.hierarchical_graph(env, 2, setting)
    graph.block("high").episodes_per_fit, graph.block("low").episodes_per_fit = 4, 3
    graph.block("high").set_frozen(False)
    return cls(env, graph, seed=5, **kw)


@pytest.mark.parametrize("setting,rounds", [("H_RWR_RWR", True), ("H_RWR_RWR", False), ("H_REPS_RWR", True)])
def test_masked_black_box_equals_runner(setting, rounds):
    """RWR and REPS on the masked engine (their fits computed for every run and applied where
    due; REPS' dual solve without host syncs), with and without learning rounds, in step and
    with runs at their own pace: the Runner's episodes, cycles, random streams and fits,
    parameters to float rounding."""
    ref = segway_h(Runner, setting, rounds=rounds)
    masked = segway_h(Runner, setting, compile="eager", rounds=rounds)
    a = [ref.learn(8), ref.evaluate(2, log=False), *ref.run_epochs([1, 2], 6, 3)]
    b = [masked.learn(8), masked.evaluate(2, log=False), *masked.run_epochs([1, 2], 6, 3)]
    assert len(a) == len(b) == 4
    for sa, sb in zip(a, b):
        assert torch.equal(sa.episodes, sb.episodes) and torch.equal(sa.steps, sb.steps)
        assert torch.equal(sa.busy_cycles, sb.busy_cycles)
        torch.testing.assert_close(sa.J, sb.J, rtol=1e-6, atol=1e-6)
    assert ref.total_cycles == masked.total_cycles and torch.equal(ref.run_cycles, masked.run_cycles)
    assert torch.equal(ref.env.rng.counter, masked.env.rng.counter)
    for name in ("high", "low"):
        x, y = ref.graph.block(name), masked.graph.block(name)
        assert torch.equal(x.n_fits, y.n_fits) and x.n_fits.min() >= 2
        assert torch.equal(x._rng.counter, y._rng.counter)
        torch.testing.assert_close(x.agent.distribution.mu, y.agent.distribution.mu, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(x.agent.distribution.sigma, y.agent.distribution.sigma, rtol=1e-5, atol=1e-6)
    assert not torch.equal(ref.graph.block("low").agent.distribution.sigma, torch.full((2, 3), 2.0))  # it learned


class MedianBlackBox(BlackBoxAgent):
    """A user's black-box agent: mu moves to the best sample, sigma stays (its one method)."""

    def _fit_rows(self, sub, valid, do):  # noqa: ANN001, ANN202
        j, _ = self._returns(sub, valid, do)
        best = torch.where(valid, j, torch.full_like(j, -torch.inf)).argmax(1)
        theta = sub["_buf_theta"][torch.arange(best.shape[0]), best]
        return {"mu": torch.where(do.unsqueeze(-1), theta, sub["mu"]), "sigma": sub["sigma"]}


def test_a_users_black_box_agent_runs_on_the_masked_engine_as_on_the_runner():
    """An agent in the one agent form (here a BlackBoxAgent subclass with its own fit, and a
    PGPE subclass) runs on the masked engine with no masked version written for it."""
    def run(compile: str | None, agent_cls: type) -> tuple:
        env = ShipSteering(small=True, batch_size=[2, 2], seed=0)
        policy = DeterministicPolicy(small.ship_tiles())
        dist = GaussianDiagonalDistribution(torch.zeros(policy.n_params), 0.4)
        agent = agent_cls(policy, dist, AdaptiveStep(1.0), runs=2) if issubclass(agent_cls, PGPE) else \
            agent_cls(policy, dist, runs=2)
        graph = ControlGraph([LearningBlock("user", agent, ["observation"], "action", "reward",
                                            episodes_per_fit=4)], env=env)
        runner = Runner(env, graph, seed=3, compile=compile)
        stats = runner.learn(12)
        return stats, agent.distribution.mu.detach().clone(), graph.block("user").n_fits.clone()

    class TunedPGPE(PGPE):
        pass

    for agent_cls in (MedianBlackBox, TunedPGPE):
        (a, mu_a, fits_a), (b, mu_b, fits_b) = run(None, agent_cls), run("eager", agent_cls)
        assert torch.equal(a.episodes, b.episodes) and torch.equal(fits_a, fits_b) and fits_a.min() >= 2
        torch.testing.assert_close(a.J, b.J, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(mu_a, mu_b, rtol=1e-6, atol=1e-6)
        assert mu_a.abs().sum() > 0  # it learned


def test_unsupported_graphs_and_calls_are_refused():
    from tests.test_host_agents import flat_reinforce

    with pytest.raises(NotImplementedError, match="block\\(s\\) 'flat' run their agent on the host"):
        flat_reinforce("aot")  # one exported graph, no host calls
    runner = ship_small_h(Runner, 2, 2, "2018", compile="eager")
    with pytest.raises(NotImplementedError, match="before_epoch"):
        runner.run_epochs([0, 1], 2, 1, before_epoch=lambda epoch, graph, runs: None)


def scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.mark.parametrize("estimator", ["2018", "correct"])
def test_masked_run_epochs_equals_runner(tmp_path, estimator):
    """Runs at their own pace: each run moves on to its next phase inside the masked cycle.
    Same per-epoch stats, cycles, random streams, learned parameters and logged scalars as
    the Runner's ``run_epochs`` (runs in different phases on the same cycles)."""
    ref = ship_small_h(Runner, 2, 3, estimator, log_dir=tmp_path / "ref")
    masked = ship_small_h(Runner, 2, 3, estimator, compile="eager", log_dir=tmp_path / "masked")
    a, b = ref.run_epochs([0, 1, 2, 3], 8, 3), masked.run_epochs([0, 1, 2, 3], 8, 3)
    assert len(a) == len(b) == 4
    for sa, sb in zip(a, b):
        assert torch.equal(sa.episodes, sb.episodes) and torch.equal(sa.steps, sb.steps)
        assert torch.equal(sa.busy_cycles, sb.busy_cycles)
        torch.testing.assert_close(sa.J, sb.J, rtol=1e-5, atol=1e-5)
    assert (ref.total_cycles, ref.total_steps) == (masked.total_cycles, masked.total_steps)
    assert torch.equal(ref.run_cycles, masked.run_cycles) and ref.run_cycles[0] != ref.run_cycles[1]
    assert torch.equal(ref.env.rng.counter, masked.env.rng.counter)
    for x, y in zip(learned(ref), learned(masked)):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)
    ref.close()
    masked.close()
    want, got = scalars(tmp_path / "ref"), scalars(tmp_path / "masked")
    assert set(want) == set(got) and "low/return" in want and "learn/J" in want
    for tag in want:
        assert [s for s, _ in want[tag]] == [s for s, _ in got[tag]], tag
        torch.testing.assert_close(torch.tensor([v for _, v in got[tag]]), torch.tensor([v for _, v in want[tag]]),
                                   rtol=1e-4, atol=1e-4, msg=tag)


def test_recipe_runs_on_the_masked_engine(tmp_path, capsys):
    from tests.test_recipes import TINY, only_run_dir, run_recipe

    run_recipe("ship_steering_small", ["--engine", "masked", "--out", str(tmp_path), *TINY])
    folder = only_run_dir(tmp_path)
    assert (folder / "DONE").exists() and (folder / "trajectories.png").exists()
    run_recipe("ship_steering_small", ["--engine", "masked", "--async-epochs", "2", "--out", str(tmp_path / "async"),
                                       *TINY])
    assert (only_run_dir(tmp_path / "async") / "DONE").exists()
    run_recipe("segway", ["--engine", "masked", "--out", str(tmp_path / "segway"), *TINY])  # RWR, rounds
    assert (only_run_dir(tmp_path / "segway") / "DONE").exists()
    run_recipe("ship_steering_small", ["--engine", "masked", "--setting", "REPS", "--out", str(tmp_path / "reps"),
                                       *TINY])
    assert (only_run_dir(tmp_path / "reps") / "DONE").exists()


def test_ship_big_h_random_starts_are_the_same(tmp_path, monkeypatch):
    """Ship big H: episodes start at random states, drawn in the masked partial reset from the
    env's per-run stream, as in the Runner's; the ahead-of-time compiled cycle plays the same
    episodes (its export once failed on this graph: the reset branches' layouts differed), with
    the recipe's reset pass on every cycle and so every entry it changes written in place."""
    import ship_steering_big as big

    def make(cls: type, **kw: object) -> Runner:
        env = ShipSteering(small=False, batch_size=[2, 2], seed=0)
        return cls(env, big.hierarchical_graph(env, 2, big.make_parser().parse_args([])), seed=1, **kw)

    ref, masked = make(Runner), make(Runner, compile="eager")
    a, b = ref.learn(3), masked.learn(3)  # the third episode of each run starts in a partial reset
    assert torch.equal(a.steps, b.steps) and ref.total_cycles == masked.total_cycles
    torch.testing.assert_close(a.J, b.J, rtol=1e-5, atol=1e-5)
    assert torch.equal(ref.env.rng.counter, masked.env.rng.counter)
    assert ref.env.rng.counter.tolist() == [2, 2]  # the full reset's draw and the partial one's
    torch.testing.assert_close(ref.env.state, masked.env.state)
    monkeypatch.setenv("HCGL_AOT_CACHE", str(tmp_path))
    aot = make(Runner, compile="aot", skip_idle_resets=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # not the torch.compile fallback
        c = aot.learn(3)
    assert {"tab", "ret", "theta"} <= set(aot._aot.kept)  # written in place, not outputs of the package
    assert torch.equal(b.steps, c.steps) and aot.total_cycles == masked.total_cycles
    torch.testing.assert_close(b.J, c.J, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(aot.env.state, masked.env.state, rtol=1e-4, atol=1e-4)
    assert aot._aot.compiled == 1


def masked_toy(name: str, n: int, R: int = 3, E: int = 4) -> tuple:
    """A toy agent (``tests.agent_toys.AGENTS[name]``), its masked protocol for E elements, a
    generator seeded with ``n`` and a ``[R, E]`` mask of ``n`` random elements."""
    from hcgl_torch.engine.agents import masked_agent
    from tests.agent_toys import AGENTS

    agent = AGENTS[name](R)
    gen = torch.Generator().manual_seed(n)
    mask = torch.zeros(R * E, dtype=torch.bool)
    mask[torch.randperm(R * E, generator=gen)[:n]] = True
    return agent, masked_agent(agent, E, 10, 5), gen, mask.reshape(R, E)


@pytest.mark.parametrize("starts", [0, 3, 10])
def test_black_box_draws_the_starting_elements_as_the_full_draw(starts):
    """Where no element starts nothing is drawn; where at most START_DRAWS do, only their
    parameters are (their rows of the full draw); otherwise all are: the same theta and
    counters either way, eagerly and as exported conds, also inside another cond's branch."""
    from hcgl_torch.agents.state import START_DRAWS, normal_where
    from hcgl_torch.rng import CounterRNG

    R, E = 3, 4
    agent, masked, gen, mask = masked_toy("rwr", starts, R, E)
    theta = torch.randn(R, E, 2, generator=gen)
    mu, sigma = torch.randn(R, 2, generator=gen), torch.rand(R, 2, generator=gen) + 0.1
    seeds, counter = torch.tensor([4, 5, 6]), torch.tensor([0, 3, 1])
    ref = CounterRNG(seeds, 7, counter)
    want = torch.where(mask.unsqueeze(-1), agent.distribution.sample(ref, E, mask.any(1), mu=mu, sigma=sigma), theta)
    hashes = CounterRNG.row_index_hashes((R, E, 2))
    assert (0 < starts <= START_DRAWS) == (starts == 3)

    def draw(theta, mu, sigma, mask, seeds, counter):  # noqa: ANN001, ANN202
        rng = CounterRNG(seeds, 7, counter)
        return normal_where(theta, mu.unsqueeze(1), sigma, mask, rng, (R, E, 2), hashes), rng.counter

    class Draw(torch.nn.Module):
        def forward(self, *args: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return draw(*args)

    class InResetPass(torch.nn.Module):  # the engine's reset pass: the draw inside a cond's branch
        def forward(self, *args: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return torch.cond(args[3].any(), draw, lambda *a: (a[0].clone(), a[5].clone()), args)

    def conds(graph_module: torch.nn.Module) -> int:
        return sum(n.target is torch.ops.higher_order.cond for m in graph_module.modules()
                   if isinstance(m, torch.fx.GraphModule) for n in m.graph.nodes)

    args = (theta, mu, sigma, mask, seeds, counter)
    exported = torch.export.export(Draw(), args, strict=False).module()
    nested = torch.export.export(InResetPass(), args, strict=False).module()
    assert conds(exported) == 2  # any start?, then at most START_DRAWS?
    assert conds(nested) == 3  # not the full draw: export traces a branch with dynamo
    for got, got_counter in (draw(*args), exported(*args), nested(*args)):
        assert torch.equal(got, want) and torch.equal(got_counter, ref.counter)


@pytest.mark.parametrize("emits", [0, 3, 10])
def test_gpomdp_act_draws_the_emitting_elements_as_the_policy(emits):
    """Masked GPOMDP's act computes the Gaussian noise of the emitting elements alone: their
    actions and the counters are policy.sample's, eagerly and exported; the others get the mean."""
    from hcgl_torch.rng import CounterRNG, RunRNG

    R, E = 3, 4
    agent, masked, gen, mask = masked_toy("gpomdp", emits, R, E)
    agent.setup(1, 1, E, RunRNG(torch.arange(R)))
    masked.enter()  # the fixed layout
    obs = torch.randn(R, E, 1, generator=gen)
    W, std = torch.randn(R, 1, 1, generator=gen), torch.rand(R, 1, generator=gen) + 0.1
    seeds, counter = torch.tensor([4, 5, 6]), torch.tensor([0, 3, 1])
    ref = CounterRNG(seeds, 7, counter)
    full = agent.policy.sample(obs, ref, False, mask.any(1), weights=W, std=std)
    want = torch.where(mask.unsqueeze(-1), full, agent.policy.mean(obs, W))

    class Act(torch.nn.Module):
        def forward(self, obs, mask, W, std, seeds, counter):  # noqa: ANN001, ANN201
            rng = CounterRNG(seeds, 7, counter)
            return masked.act({"W": W, "std": std}, obs, mask, rng), rng.counter

    args = (obs, mask, W, std, seeds, counter)
    exported = torch.export.export(Act(), args, strict=False).module()
    for got, got_counter in (Act()(*args), exported(*args)):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
        assert torch.equal(got_counter, ref.counter)


@pytest.mark.parametrize("name", ["pgpe", "rwr", "reps"])
@pytest.mark.parametrize("fitting", [0, 2, 7])
def test_black_box_fit_of_the_fitting_runs_rows(name, fitting):
    """A black-box fit in the fixed layout, computed on the fitting runs' rows alone (at most
    FIT_ROWS fit) or on all runs, gives every run's new mu and sigma as the growing layout's
    fit (the fitting runs' rows, trimmed to their used slots) does: fitting runs updated, the
    others unchanged; eagerly and as exported conds."""
    from hcgl_torch.agents.state import FIT_ROWS, GROWING, Layout
    from tests.agent_toys import AGENTS

    R, N = 9, 6
    agent = AGENTS[name](R)
    d = agent.distribution.dim
    gen = torch.Generator().manual_seed(fitting)
    mu, sigma = torch.randn(R, d, generator=gen), torch.rand(R, d, generator=gen) + 0.2
    st = {"mu": mu, "sigma": sigma, "_count": torch.randint(2, N + 1, (R,), generator=gen),
          "_buf_theta": torch.randn(R, N + 1, d, generator=gen),
          "_buf_j": -100 * torch.rand(R, N + 1, generator=gen, dtype=torch.float64)}
    if agent.records_origin:
        for k, v in (("_buf_origin_mu", mu), ("_buf_origin_sigma", sigma)):
            st[k] = v.unsqueeze(1) + 0.1 * torch.rand(R, N + 1, d, generator=gen)
    do = torch.zeros(R, dtype=torch.bool)
    do[torch.randperm(R, generator=gen)[:fitting]] = True
    assert (0 < fitting <= FIT_ROWS) == (fitting == 2)
    want = agent.update_s(dict(st), do) if fitting else {"mu": mu, "sigma": sigma}
    assert torch.equal(want["mu"][~do], mu[~do]) and (fitting == 0 or not torch.equal(want["mu"][do], mu[do]))
    agent.layout = Layout(slots=N)
    rows = {k: v.reshape(R * (N + 1), *v.shape[2:]) if k in agent.slot_keys else v for k, v in st.items()}

    class Update(torch.nn.Module):
        def forward(self, do: torch.Tensor, *values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            out = agent.update_s(dict(zip(rows, values)), do)
            return out["mu"], out["sigma"]

    exported = torch.export.export(Update(), (do, *rows.values()), strict=False).module()
    for got in (Update()(do, *rows.values()), exported(do, *rows.values())):
        torch.testing.assert_close(got[0], want["mu"], rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(got[1], want["sigma"], rtol=1e-6, atol=1e-7)
    agent.layout = GROWING


def flat_gpomdp(cls: type, estimator: str, R: int = 5, E: int = 2, **kw: object) -> Runner:
    """The recipe's flat GPOMDP graph (horizon 5000, 200 tile features), fitting every 3
    episodes."""
    env = ShipSteering(small=True, batch_size=[R, E], seed=0)
    args = small.make_parser().parse_args(["--setting", "GPOMDP", "--gpomdp-estimator", estimator])
    graph = small.flat_graph(env, R, args)
    graph.block("gpomdp").episodes_per_fit = 3
    return cls(env, graph, seed=5, **kw)


@pytest.mark.parametrize("estimator,fit_rows,short_steps", [("2018", 4, 256), ("2018", 1, 8), ("correct", 2, 8)])
def test_masked_flat_gpomdp_equals_runner(monkeypatch, estimator, fit_rows, short_steps):
    """Flat GPOMDP's per-step table ([R, 5000, 2 d + 1], written in place, batches dropped by
    generation tags): the Runner's episodes and parameters, whether a fit reads the fitting
    runs' rows or all, the first SHORT_STEPS step indices or all; the agent gets the
    Runner's statistics back."""
    from hcgl_torch.agents import step_sums

    monkeypatch.setattr(step_sums, "FIT_ROWS", fit_rows)
    monkeypatch.setattr(step_sums, "SHORT_STEPS", short_steps)
    ref, masked = flat_gpomdp(Runner, estimator), flat_gpomdp(Runner, estimator, compile="eager")
    a = [ref.learn(9), ref.evaluate(2, log=False), ref.learn(4)]
    b = [masked.learn(9), masked.evaluate(2, log=False), masked.learn(4)]
    for sa, sb in zip(a, b):
        assert torch.equal(sa.steps, sb.steps)
        torch.testing.assert_close(sa.J, sb.J, rtol=1e-5, atol=1e-5)
    assert ref.total_cycles == masked.total_cycles
    x, y = ref.graph.block("gpomdp"), masked.graph.block("gpomdp")
    assert torch.equal(x.n_fits, y.n_fits) and x.n_fits.min() >= 3
    xs, ys = x.agent.state, y.agent.state
    if short_steps < 256:  # batches are longer: fits read the whole table
        assert int(xs["used"].max()) > short_steps
    for name in ("weights", "std"):
        torch.testing.assert_close(getattr(x.agent.policy, name), getattr(y.agent.policy, name), rtol=1e-4, atol=1e-6)
    assert torch.equal(xs["used"], ys["used"])
    runs, n = torch.arange(x.agent.runs), int(xs["used"].max())
    # rows for the steps each run's batch reached (a segment carried over a fit reached only its later ones)
    assert 0 < ys["sums"].rows_in_use <= xs["sums"].rows_in_use <= int(xs["used"].sum())
    for want, got in zip(xs["sums"].dense(runs, n + 5), ys["sums"].dense(runs, n + 5), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        assert not want[:, n:].any()
    assert not torch.equal(x.agent.policy.weights, torch.zeros_like(x.agent.policy.weights))  # it learned
