"""The baselines' update rules against hand-computed cases, and the pieces the harness runs them
with (the reuse interface, the persistent belief, the runner's returns)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from torchrl_bpr import BeliefTransform
from torchrl_bpr.baselines import (
    BeliefSelector,
    BPRSelector,
    FixedSelector,
    OPSDRLSelector,
    OracleSelector,
    PRDRLSelector,
    argmax_with_ties,
    auto_eps_u,
    default_eps_u,
    oracle_choice,
    running_mean_update,
    stable_softmax,
)
from torchrl_bpr.experiments import goal_policy, make_batched_env, run_episodes, toy_library
from torchrl_bpr.presets import get_family

ONE = torch.tensor([True])


def const(value: float) -> TensorDictModule:
    return TensorDictModule(lambda o: torch.full_like(o, value), ["observation"], ["action"])


def policies(n: int) -> list[TensorDictModule]:
    return [const(float(j)) for j in range(n)]


def episode(selector, returns) -> int:
    """One episode of a single-env selector: choose, 'play', learn from the given return."""
    selector.begin_episode(ONE)
    used = int(selector.index)
    selector.end_episode(ONE, torch.tensor([float(returns)]))
    return used


@pytest.fixture(scope="module")
def library():
    return toy_library(samples=60)


# -- BPR ----------------------------------------------------------------------------------------
MU = torch.tensor([[-10.0, -100.0], [-100.0, -10.0]])  # [task, policy]


def test_bpr_belief_update_matches_bayes_by_hand():
    bpr = BPRSelector(policies(2), MU, eps_u=100.0, tie_break="first")
    bpr.reset([1])
    # Uniform belief: expected returns tie at -55, "first" plays policy 0.
    assert episode(bpr, -100.0) == 0
    # log N(-100; mu, 100^2) differs by -0.5 * 0.9^2 = -0.405 for task 0 (mu -10), 0 for task 1.
    b0 = 1 / (1 + math.exp(0.405))
    assert torch.allclose(bpr.belief, torch.tensor([[b0, 1 - b0]], dtype=torch.float64))
    # Expected returns: policy 0 -> -10 b0 - 100 (1 - b0) < policy 1 -> -100 b0 - 10 (1 - b0).
    bpr.begin_episode(ONE)
    assert int(bpr.index) == 1
    bpr.end_episode(ONE, torch.tensor([-10.0]))  # policy 1 did well: task 1 again
    post = torch.tensor([b0 * math.exp(-0.405), 1 - b0])
    assert torch.allclose(bpr.belief[0], (post / post.sum()).double())


def test_bpr_small_eps_is_certain_and_stays_finite():
    bpr = BPRSelector(policies(2), MU, eps_u=0.01, tie_break="first")
    bpr.reset([1])
    episode(bpr, -100.0)  # z = 9000 for task 0: its likelihood underflows, the log-belief does not
    assert torch.isfinite(bpr.log_belief).all()
    assert torch.allclose(bpr.belief, torch.tensor([[0.0, 1.0]], dtype=torch.float64))


def test_bpr_selection_rules():
    mu = torch.tensor([[0.0, -5.0, -50.0], [-60.0, -5.0, 0.0]])
    belief = torch.tensor([[0.5, 0.5], [0.9, 0.1]], dtype=torch.float64)
    er = BPRSelector(policies(3), mu, eps_u=10.0)
    # Expected returns: [-30, -5, -25] and [-6, -5, -45]: the robust policy 1 both times.
    assert er.scores(belief).argmax(-1).tolist() == [1, 1]
    arg = BPRSelector(policies(2), mu[:, :2], eps_u=10.0, selection="argmax")
    assert arg.scores(belief).argmax(-1).tolist() == [0, 0]
    pi = BPRSelector(policies(3), mu, eps_u=10.0, selection="probability_of_improvement")
    # BPR-PI by hand for the first row: U+ = -5; P(U > -5 | tau, pi) = 1 - Phi((-5 - mu) / 10).
    phi = lambda z: 0.5 * math.erfc(-z / math.sqrt(2))  # noqa: E731
    by_hand = [0.5 * (1 - phi((-5 - mu[0, j].item()) / 10)) + 0.5 * (1 - phi((-5 - mu[1, j].item()) / 10))
               for j in range(3)]
    assert torch.allclose(pi.scores(belief)[0], torch.tensor(by_hand, dtype=torch.float64))
    with pytest.raises(ValueError, match="one policy per source task"):
        BPRSelector(policies(3), mu, eps_u=1.0, selection="argmax")


def test_bpr_updates_only_the_envs_in_the_mask():
    bpr = BPRSelector(policies(2), MU, eps_u=10.0, tie_break="first")
    bpr.reset([3])
    bpr.begin_episode(torch.ones(3, dtype=torch.bool))
    mask = torch.tensor([False, True, False])
    bpr.end_episode(mask, torch.tensor([-100.0]))
    assert torch.allclose(bpr.belief[[0, 2]], torch.full((2, 2), 0.5, dtype=torch.float64))
    assert bpr.belief[1].argmax() == 1
    with pytest.raises(ValueError, match="1 envs"):
        bpr.end_episode(mask, torch.tensor([1.0, 2.0]))


def test_eps_u_defaults():
    assert default_eps_u("nav2d") == 50.0 and default_eps_u("cartpole") == 10.0
    assert auto_eps_u(torch.tensor([[0.0, -200.0]])) == 20.0
    unmeasured = dataclasses.replace(get_family("nav2d"), name="mystery", eps_u=None)
    assert default_eps_u(unmeasured, torch.tensor([[0.0, -200.0]])) == 20.0


# -- PR-DRL -------------------------------------------------------------------------------------
def test_pr_drl_gains_counts_and_temperature_by_hand():
    sel = PRDRLSelector(policies(3))
    sel.reset([1], seed=0)
    # Drive the choices by hand to follow a known sequence of (policy, return).
    for j, u in ((0, 10.0), (1, 4.0), (0, 20.0)):
        sel.index[0] = j
        sel.end_episode(ONE, torch.tensor([u]))
    assert sel.gains.tolist() == [[15.0, 4.0, 0.0]]  # running means of each policy's returns
    assert sel.counts.tolist() == [[2, 1, 0]]
    assert sel.temperature.item() == pytest.approx(0.15)
    w = torch.tensor([15.0, 4.0, 0.0])
    p = torch.exp(0.15 * w) / torch.exp(0.15 * w).sum()
    assert torch.allclose(sel.probabilities(), p.double().unsqueeze(0))


def test_pr_drl_first_episode_uniform_and_seeded_draws():
    sel = PRDRLSelector(policies(4))
    sel.reset([2000], seed=3)
    assert torch.allclose(sel.probabilities(), torch.full((2000, 4), 0.25, dtype=torch.float64))
    sel.begin_episode(torch.ones(2000, dtype=torch.bool))
    counts = torch.bincount(sel.index, minlength=4)
    assert (counts > 400).all()  # about 500 each
    again = PRDRLSelector(policies(4))
    again.reset([2000], seed=3)
    again.begin_episode(torch.ones(2000, dtype=torch.bool))
    assert torch.equal(sel.index, again.index)


def test_pr_drl_and_ops_drl_lock_onto_the_same_first_policy_when_returns_are_positive():
    """With zero initial gains and returns of hundreds (Humanoid-Navigation's), both play the
    policy drawn first in every episode, and both draw the same one: the results page's
    identical rows."""
    batch, all_envs = 64, torch.ones(64, dtype=torch.bool)
    pr, ops = PRDRLSelector(policies(4)), OPSDRLSelector(policies(4))
    for sel in (pr, ops):
        sel.reset([batch], seed=0)
    first, played = None, []
    for _ in range(10):
        for sel in (pr, ops):
            sel.begin_episode(all_envs)
        assert torch.equal(pr.index, ops.index)
        first = pr.index.clone() if first is None else first
        played.append(pr.index.clone())
        returns = 200.0 + 100.0 * pr.index.to(torch.float64)
        for sel in (pr, ops):
            sel.end_episode(all_envs, returns)
    assert all(torch.equal(p, first) for p in played) and len(set(first.tolist())) == 4


def test_softmax_does_not_overflow():
    p = stable_softmax(torch.tensor([[-1e5, 0.0, -2e4], [1e6, 1e6, 0.0]], dtype=torch.float64))
    assert torch.isfinite(p).all()
    assert torch.allclose(p, torch.tensor([[0.0, 1.0, 0.0], [0.5, 0.5, 0.0]], dtype=torch.float64))
    sel = PRDRLSelector(policies(2), initial_temperature=10.0)
    sel.reset([1])
    sel.gains[:] = torch.tensor([[-1e6, 3e5]])  # nu * W = -1e7, 3e6: exp overflows unshifted
    assert torch.equal(sel.probabilities(), torch.tensor([[0.0, 1.0]], dtype=torch.float64))


def test_running_mean_update():
    w = torch.tensor([[1.0, 2.0], [0.0, 0.0]], dtype=torch.float64)
    v = torch.tensor([[1, 3], [0, 0]])
    running_mean_update(w, v, torch.tensor([1, 0]), torch.tensor([6.0, -4.0]))
    assert w.tolist() == [[1.0, 3.0], [-4.0, 0.0]] and v.tolist() == [[1, 4], [1, 0]]


# -- OPS-DRL ------------------------------------------------------------------------------------
def test_ops_drl_ucb_sequence_by_hand():
    sel = OPSDRLSelector(policies(2), tie_break="first")
    sel.reset([1])
    # ep 1: both bounds sqrt(2 ln 1 / 1) = 0, a tie -> policy 0; it returns -5.
    assert episode(sel, -5.0) == 0
    # ep 2: -5 + sqrt(2 ln 2 / 2) = -4.17 against 0 + sqrt(2 ln 2) = 1.18 -> policy 1; returns 3.
    assert torch.allclose(sel.upper_bounds(), torch.tensor(
        [[-5 + math.sqrt(math.log(2)), math.sqrt(2 * math.log(2))]], dtype=torch.float64))
    assert episode(sel, 3.0) == 1
    # ep 3: -5 + sqrt(ln 3) against 3 + sqrt(ln 3) -> policy 1; returns 1, W_1 = (3 + 1) / 2.
    assert episode(sel, 1.0) == 1
    assert sel.gains.tolist() == [[-5.0, 2.0]] and sel.counts.tolist() == [[1, 2]]
    # ep 4: -5 + sqrt(2 ln 4 / 2) = -3.82 against 2 + sqrt(2 ln 4 / 3) = 2.96.
    bounds = sel.upper_bounds()[0]
    assert bounds[0].item() == pytest.approx(-5 + math.sqrt(math.log(4)))
    assert bounds[1].item() == pytest.approx(2 + math.sqrt(2 * math.log(4) / 3))
    assert episode(sel, 0.0) == 1


def test_ops_drl_zero_gains_explore_every_policy_when_returns_are_negative():
    # nav2d-like: returns far below the zero initial gain, so each unused arm looks better.
    sel = OPSDRLSelector(policies(4))
    sel.reset([1], seed=1)
    used = [episode(sel, -1000.0 + 10 * k) for k in range(4)]
    assert sorted(used) == [0, 1, 2, 3]


def test_random_tie_break_is_seeded_and_uniform():
    scores = torch.zeros(1000, 3)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a = argmax_with_ties(scores, generator=g1)
    assert torch.equal(a, argmax_with_ties(scores, generator=g2))
    assert (torch.bincount(a, minlength=3) > 250).all()
    assert argmax_with_ties(torch.tensor([[0.0, 2.0, 2.0]]), tie_break="first").item() == 1
    assert argmax_with_ties(torch.tensor([[0.0, 2.0, 1.0]]), generator=g1).item() == 1


# -- oracle, fixed, interface -------------------------------------------------------------------
def test_oracle_choice_and_fixed_selector():
    assert oracle_choice(torch.tensor([[-5.0, -1.0], [3.0, 3.0]])).tolist() == [1, 0]
    sel = OracleSelector(policies(3), index=torch.tensor([2, 0]))
    sel.reset([2])
    sel.begin_episode(torch.ones(2, dtype=torch.bool))
    td = sel(TensorDict(observation=torch.zeros(2, 1), batch_size=[2]))
    assert td["policy_index"].tolist() == [2, 0] and td["action"].squeeze(-1).tolist() == [2.0, 0.0]
    sel.end_episode(torch.ones(2, dtype=torch.bool), torch.tensor([1.0, 2.0]))
    sel.begin_episode(torch.ones(2, dtype=torch.bool))
    assert sel.index.tolist() == [2, 0]
    with pytest.raises(ValueError, match=r"\[0, 3\)"):
        FixedSelector(policies(3), index=3)


def test_selector_protocol_errors():
    sel = PRDRLSelector(policies(2))
    with pytest.raises(RuntimeError, match="reset"):
        sel.begin_episode(ONE)
    sel.reset([1])
    with pytest.raises(RuntimeError, match="never began"):
        sel.end_episode(ONE, torch.tensor([0.0]))
    with pytest.raises(RuntimeError, match="begin_episode"):
        sel(TensorDict(observation=torch.zeros(1, 1), batch_size=[1]))
    sel.begin_episode(ONE)
    with pytest.raises(ValueError, match="batch"):
        sel(TensorDict(observation=torch.zeros(2, 1), batch_size=[2]))


# -- the method behind the interface ------------------------------------------------------------
@pytest.mark.parametrize("carry", [True, False])
def test_persistent_belief_carries_over_episode_resets(library, carry):
    env = TransformedEnv(make_batched_env("nav2d", [{"goal": (10.0, 10.0)}] * 2, seed=0),
                         BeliefTransform(library.likelihood(), carry_over=carry))
    actor = BeliefSelector(library).actor
    with torch.no_grad():
        td = env.rollout(30, actor, break_when_any_done=False)
    done = td["next", "done"][0].squeeze(-1).nonzero().reshape(-1)
    assert done.numel() >= 1
    t = int(done[0])
    after_reset = td["belief"][0, t + 1]
    if carry:
        assert torch.equal(after_reset, td["next", "belief"][0, t])
    else:
        assert torch.allclose(after_reset, torch.full((4,), 0.25, dtype=torch.float64))
    # A full reset (a new target) always starts from the prior.
    assert torch.allclose(env.reset()["belief"], torch.full((2, 4), 0.25, dtype=torch.float64))


def test_belief_selector_checks_sizes(library):
    with pytest.raises(ValueError, match="4 source tasks but there are 2"):
        BeliefSelector(library.policies[:2], library.likelihood())


# -- the runner feeds the rules the right returns -----------------------------------------------
def test_runner_returns_and_discounted_gains_by_hand():
    # Towards (3, 0) from the origin: rewards -2.1, -1.1, -0.1 (distance + 0.1 |a|^2), then the
    # goal: return -3.3, discounted (gamma 0.5) -2.1 - 0.55 - 0.025 = -2.675 each episode.
    sel = PRDRLSelector([goal_policy((3.0, 0.0), gain=10.0)])
    env = make_batched_env("nav2d", [{"goal": (3.0, 0.0)}] * 2, seed=0)
    log = run_episodes(env, sel, episodes=3, gamma=0.5, seed=0)
    assert log.lengths.tolist() == [[3, 3, 3]] * 2
    assert torch.allclose(log.returns, torch.full((2, 3), -3.3, dtype=torch.float64), atol=1e-5)
    assert torch.allclose(log.discounted, torch.full((2, 3), -2.675, dtype=torch.float64), atol=1e-5)
    # The selector learnt from the discounted returns, once per episode.
    assert torch.allclose(sel.gains, torch.full((2, 1), -2.675, dtype=torch.float64), atol=1e-5)
    assert sel.counts.tolist() == [[3], [3]]
    assert torch.allclose(sel.temperature, torch.full((2,), 0.15, dtype=torch.float64))
    assert log.episode[0].tolist()[:9] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert (log.policy_index[:, :9] == 0).all()


def test_vector_and_serial_backends_agree_on_nav2d():
    tasks = [{"goal": (10.0, 10.0)}, {"goal": (-7.0, -7.5)}]
    sel = lambda: FixedSelector([goal_policy((10.0, 10.0)), goal_policy((-7.0, -7.0))],  # noqa: E731
                                index=torch.tensor([0, 1]))
    logs = [run_episodes(make_batched_env("nav2d", tasks, seed=0, backend=b), sel(), 2)
            for b in ("vector", "serial")]
    assert torch.equal(logs[0].returns, logs[1].returns)
    assert torch.equal(logs[0].lengths, logs[1].lengths)


@pytest.mark.parametrize("name", ["bpr", "pr_drl", "ops_drl", "oracle"])
def test_docstring_examples(name):
    import doctest
    import importlib

    module = importlib.import_module(f"torchrl_bpr.baselines.{name}")
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_the_log_counts_executed_and_recorded_steps():
    """The full-batch loop steps an env that has finished until the slowest is done; the
    compacted loop (the default) steps only the envs still playing: both are counted."""
    toward = goal_policy((3.0, 0.0))
    tasks = [{"goal": (3.0, 0.0)}, {"goal": (6.0, 0.0)}]
    full = run_episodes(make_batched_env("nav2d", tasks, seed=0), FixedSelector([toward], index=0),
                        episodes=1, compact=False)
    assert full.recorded_steps == int(full.lengths.sum()) < full.executed_steps
    assert full.executed_steps == 2 * int(full.lengths.max())
    log = run_episodes(make_batched_env("nav2d", tasks, seed=0), FixedSelector([toward], index=0),
                       episodes=1)
    assert log.executed_steps == log.recorded_steps == full.recorded_steps
