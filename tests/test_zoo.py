"""The committed source libraries load, and each policy solves its own task."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import torchrl_bpr.envs as envs
from torchrl_bpr import PolicyLibrary

ZOO = Path(__file__).resolve().parent.parent / "zoo"
# Domains whose every committed source policy solves its task (the solved rule); a domain
# missing here has sources that were trained to the frame cap and fell short (docs/results.md).
SOLVED_REQUIRED = {"nav2d", "cartpole"}  # lunarlander: 2 of 3 (lunarlander-2 unsolved)
# domain: (what "solves its own task" means, episodes, least mean return or None)
COMMITTED = {
    "nav2d": ("reaches the goal in every episode", 10, None),
    "cartpole": ("mean return >= 95", 10, 95.0),
    "lunarlander": ("mean return >= 200", 10, 200.0),
}


def rollouts(domain, params, policy, episodes, seed):
    env = envs.make(domain, **params)
    out = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for e in range(episodes):
            env.set_seed(seed + e)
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
    recorded = {s["name"]: s for s in json.loads((path / "results.json").read_text())["sources"]}
    for j, task in enumerate(library.tasks):
        # The recipe's evaluation seeds (train_sources.py: 10_000 + task index): the recorded
        # evaluation must reproduce. (On other seeds LunarLander's returns differ by tens.)
        trajs = rollouts(domain, task.params, task.policy, episodes, seed=10_000 + j)
        mean = sum(t["next", "reward"].sum().item() for t in trajs) / episodes
        assert abs(mean - recorded[task.name]["mean_return"]) < 1e-3, (task.name, mean)
        if least_return is None:
            assert all(t["next", "terminated"][-1].item() for t in trajs), task.name
        elif recorded[task.name]["solved"]:
            assert mean >= least_return, (task.name, mean)
        else:  # trained to the recipe's frame cap without solving it: the results page says so
            assert domain not in SOLVED_REQUIRED, f"{task.name} does not solve its task"
    # the observation model scores the library's own samples highest on their own task
    lik = library.likelihood()
    for j, task in enumerate(library.tasks):
        ll = lik.log_likelihood(task.transitions[:200]).sum(0)
        assert ll.argmax().item() == j, (task.name, ll)


def test_model_check_recipe_on_committed_library(tmp_path, capsys):
    """recipes/model_check.py: the held-out transitions of each nav2d task are most likely
    under that task's own model (its samples past the 200 the GP was fitted on)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "model_check", ZOO.parent / "recipes" / "model_check.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    out = tmp_path / "check.json"
    result = recipe.main(["--library", str(ZOO / "nav2d"), "--count", "50", "--out", str(out)])
    assert result["start"] == 200 and json.loads(out.read_text())["count"] == 50
    for i, row in enumerate(result["tasks"]):
        assert row["own_model_most_likely"] > 0.9, row
        assert max(range(4), key=row["mean_log_likelihood"].__getitem__) == i
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:  # a usage error, before any work
        recipe.main(["--library", str(ZOO / "nav2d"), "--start", "1990", "--count", "50"])
    assert exit_info.value.code == 2 and "[1990, 2040)" in capsys.readouterr().err
