"""The committed source libraries load, and each policy solves its own task."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import torchrl_bpr.envs as envs
from torchrl_bpr import PolicyLibrary

ZOO = Path(__file__).resolve().parent.parent / "zoo"
# domain: (what "solves its own task" means, episodes, least mean return or None)
COMMITTED = {
    "nav2d": ("reaches the goal in every episode", 10, None),
    "cartpole": ("mean return >= 95", 10, 95.0),
    "lunarlander": ("mean return >= 200", 10, 200.0),
}


def rollouts(domain, params, policy, episodes):
    env = envs.make(domain, **params)
    out = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for e in range(episodes):
            env.set_seed(1234 + e)
            out.append(env.rollout(10_000, policy))
    env.close()
    return out


@pytest.mark.parametrize("domain", sorted(COMMITTED))
def test_committed_library_policies_solve_their_tasks(domain):
    path = ZOO / domain
    assert (path / "manifest.json").exists(), (
        f"zoo/{domain} is missing: python recipes/train_sources.py --domain {domain} --out zoo/{domain}"
    )
    library = PolicyLibrary.load(path)
    info = envs.get_domain(domain)
    assert library.domain == domain and len(library) == len(info.sources)
    assert [t.params for t in library.tasks] == [
        {k: list(v) if isinstance(v, tuple) else v for k, v in s.items()} for s in info.sources
    ]
    _, episodes, least_return = COMMITTED[domain]
    for task in library.tasks:
        trajs = rollouts(domain, task.params, task.policy, episodes)
        if least_return is None:
            assert all(t["next", "terminated"][-1].item() for t in trajs), task.name
        else:
            mean = sum(t["next", "reward"].sum().item() for t in trajs) / episodes
            assert mean >= least_return, (task.name, mean)
    # the observation model scores the library's own samples highest on their own task
    lik = library.likelihood()
    for j, task in enumerate(library.tasks):
        ll = lik.log_likelihood(task.transitions[:200]).sum(0)
        assert ll.argmax().item() == j, (task.name, ll)
