"""The committed source libraries load, and each policy solves its own task."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import pytest
import torch
from contract import RETURN_ATOL, RETURN_RTOL, assert_close_across_machines
from torchrl.envs.utils import ExplorationType, set_exploration_type

import torchrl_bpr.envs as envs
from torchrl_bpr import PolicyLibrary
from torchrl_bpr.trainers import collect_mixed_transitions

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
# Families whose trajectories are chaotic (Box2D, MuJoCo contacts): a last-bit difference between
# two CPUs changes an episode, so a recorded mean return reproduces only statistically there
# (docs/determinism.md); the others' returns reproduce within RETURN_RTOL.
CHAOTIC = {"lunarlander", "ant", "humanoid"}


def assert_reproduces(domain: str, name: str, mean: float, recorded: dict) -> None:
    """``mean`` (this machine's) against the recorded evaluation ``recorded``: within the
    contract's tolerance, or for a chaotic family within four standard errors of the difference
    of two means of its episodes (``returns``)."""
    expected = recorded["mean_return"]
    if domain not in CHAOTIC:
        assert math.isclose(mean, expected, rel_tol=RETURN_RTOL, abs_tol=RETURN_ATOL), (
            name, mean, expected)
        return
    returns = torch.tensor(recorded["returns"], dtype=torch.float64)
    bound = 4 * returns.std().item() * math.sqrt(2 / returns.numel())
    assert abs(mean - expected) <= bound, (name, mean, expected, bound)


def rollouts(domain, params, policy, episodes, seed):
    env = envs.make(domain, **params)
    out = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for e in range(episodes):
            env.set_seed(seed + e)
            out.append(env.rollout(10_000, policy))
    env.close()
    return out


@pytest.mark.parametrize("domain", [pytest.param(d, marks=pytest.mark.slow) if d == "lunarlander"
                                    else d for d in sorted(COMMITTED)])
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
        assert_reproduces(domain, task.name, mean, recorded[task.name])
        if least_return is None:
            assert all(t["next", "terminated"][-1].item() for t in trajs), task.name
        elif recorded[task.name]["solved"]:
            # the recorded evaluation solved; a chaotic family's rerun is checked against it
            assert recorded[task.name]["mean_return"] >= least_return, task.name
            assert domain in CHAOTIC or mean >= least_return, (task.name, mean)
        else:  # trained to the recipe's frame cap without solving it: the results page says so
            assert domain not in SOLVED_REQUIRED, f"{task.name} does not solve its task"
    # the observation model scores the library's own samples highest on their own task (a
    # library committed without its transitions: 200 fresh ones of each task)
    lik = library.likelihood()
    for j, task in enumerate(library.tasks):
        ll = lik.log_likelihood(own_samples(domain, library, j, 200)).sum(0)
        assert ll.argmax().item() == j, (task.name, ll)


def own_samples(domain: str, library: PolicyLibrary, j: int, n: int):
    """The first ``n`` stored transitions of task ``j``, or ``n`` sampled as the source recipe
    samples them (under every library policy, with the family's exploration noise) when the
    library was committed without its transitions."""
    task = library.tasks[j]
    if task.transitions is not None:
        return task.transitions[:n]
    make_env = functools.partial(envs.make, domain, **task.params)
    return collect_mixed_transitions(make_env, library.policies, n, seed=j,
                                     exploration_sigma=envs.get_domain(domain).training.exploration)


#: Libraries whose sources trained until they solved their task on the held-out episode seeds
#: too (SourceTraining.confirm_heldout); committed light (no transitions).
CONFIRMED = [d for d in ("ant", "humanoid") if (ZOO / d / "manifest.json").exists()]
#: Confirmed libraries committed part-way, with the number of their first sources trained so
#: far (``train_sources --tasks`` goes on from them); every other one holds all its sources.
PARTIAL: dict[str, int] = {}


def test_the_partly_committed_libraries_are_the_ones_listed():
    for domain in CONFIRMED:
        library = PolicyLibrary.load(ZOO / domain)
        count = len(envs.get_domain(domain).sources)
        assert len(library) == PARTIAL.get(domain, count), (
            f"zoo/{domain} holds {len(library)} of {count} sources: "
            f"python recipes/train_sources.py --domain {domain} --out zoo/{domain}")


@pytest.mark.slow
@pytest.mark.parametrize("domain", CONFIRMED)
def test_committed_library_sources_solve_on_their_held_out_seeds(domain):
    from torchrl_bpr.sources import heldout_seed
    from torchrl_bpr.trainers import evaluate_policy

    library = PolicyLibrary.load(ZOO / domain)
    family = envs.get_domain(domain)
    assert family.training.confirm_heldout and family.solved is not None
    # the first sources, in order (a partly committed library: PARTIAL)
    assert library.names == [f"{domain}-{i}" for i in range(len(library))], library.names
    assert all(t.transitions is None for t in library.tasks)  # light: policies and models
    recorded = {s["name"]: s for s in json.loads((ZOO / domain / "results.json").read_text())
                ["sources"]}
    for j, task in enumerate(library.tasks):
        entry = recorded[task.name]
        assert entry["solved"] and entry["heldout"]["solved"], task.name
        assert family.solved(entry) and family.solved(entry["heldout"]), task.name
        make_env = functools.partial(envs.make, domain, **task.params)
        again = evaluate_policy(make_env, task.policy, family.training.eval_episodes,
                                seed=heldout_seed(j), success_key=family.success_key)
        assert_reproduces(domain, task.name, again["mean_return"], entry["heldout"])


@pytest.mark.slow
@pytest.mark.parametrize("domain", CONFIRMED)
def test_committed_library_models_rank_their_own_task_first(domain):
    library = PolicyLibrary.load(ZOO / domain)
    lik = library.likelihood()
    for j, task in enumerate(library.tasks):
        ll = lik.log_likelihood(own_samples(domain, library, j, 200)).sum(0)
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


@pytest.mark.parametrize("domain", ["nav2d", "cartpole",
                                    pytest.param("lunarlander", marks=pytest.mark.slow)])
def test_model_check_readme_command_on_every_committed_library(domain, capsys):
    """``python recipes/model_check.py --library zoo/D`` with its defaults: every stored
    transition past the model's samples, each task's own model most likely on most of them."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "model_check", ZOO.parent / "recipes" / "model_check.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    manifest = json.loads((ZOO / domain / "manifest.json").read_text())
    fitted = manifest["metadata"]["config"]["model_samples"]
    stored = {t["name"]: t["num_transitions"] for t in manifest["tasks"]}
    result = recipe.main(["--library", str(ZOO / domain)])
    assert result["start"] == fitted
    assert [row["count"] for row in result["tasks"]] == [stored[n] - fitted for n in result["models"]]
    assert result["count"] == stored[result["models"][0]] - fitted
    for i, row in enumerate(result["tasks"]):
        assert max(range(len(result["models"])), key=row["mean_log_likelihood"].__getitem__) == i
        assert row["own_model_most_likely"] > 0.5, row
        # each source as a target: two runs, and the belief settles on the source itself
        ident = row["identification"]
        assert len(ident["identification_steps"]) == 2 and ident["correct_source_rate"] >= 0.5
    capsys.readouterr()


# log_likelihood of the first two stored transitions of every task (rows: task 0's two, task 1's
# two, ...; columns: the library's tasks), computed with one intra-op thread as the tests run
# (conftest) when the libraries' models were refitted with the selected observation model
# (`python recipes/train_sources.py --domain D --out zoo/D`), on an AVX-512 CPU. Loading a
# committed library must run the same arithmetic: bit for bit on that CPU, within the
# contract's LOG_LIKELIHOOD_RTOL on others (docs/determinism.md); the module built from the
# manifest's keywords is compared bit for bit, in this process.
RECORDED_LOG_LIKELIHOODS = {
    "cartpole": [
        [32.043471994078956, -87757.10940118037],
        [32.617737143986446, -224803.26527953224],
        [-220615.26037696362, 32.663211540260804],
        [-9260.775028389193, 31.7426169333755],
    ],
    "lunarlander": [
        [40.86660216725858, 25.131962796232553, 31.78624466785019],
        [41.444648781070306, 32.194210345598094, 31.870583675858978],
        [29.5128272779232, 34.21336364219549, 26.516078364511888],
        [26.120888519035883, 35.215444276759825, 29.536159989538994],
        [34.51747487004593, 33.536078751231344, 38.73369236303002],
        [29.279411259112308, 28.59419814883179, 38.55517077769788],
    ],
    "nav2d": [
        [1.6279889224851252, -14.027740850818018, -7.359044488702355, -5.739663090000021],
        [1.397404397588322, -9.902035162322415, -3.1253607643487, 0.5734485172391703],
        [-16.930580925738067, 1.9799509172061691, -18.71512781461491, -20.02470109505322],
        [-9.649597317253892, 1.8585421504840787, -8.75196986150997, -5.983715998356319],
        [-13.236902459710592, -20.622548367268784, 1.7116866456244422, -18.94364723237168],
        [-23.77561785156046, -23.23095788819739, 0.5482329869108518, -22.084192047372177],
        [-15.828282206232474, -24.664802960521456, -18.729629351175337, 1.9002533869052478],
        [-18.01301325410916, -0.6652014586590898, -20.203623528445018, 1.917877766045614],
    ],
}


@pytest.mark.parametrize("domain", sorted(RECORDED_LOG_LIKELIHOODS))
def test_committed_library_likelihoods_are_unchanged(domain):
    library = PolicyLibrary.load(ZOO / domain)
    lik = library.likelihood()
    ll = torch.cat([lik.log_likelihood(t.transitions[:2]) for t in library.tasks])
    expected = torch.tensor(RECORDED_LOG_LIKELIHOODS[domain], dtype=torch.float64)
    assert_close_across_machines(ll, expected)  # recorded on another CPU
    # and the same module as one built from the manifest's settings given as keywords
    manifest = json.loads((ZOO / domain / "manifest.json").read_text())
    by_keywords = type(lik)(library.signal, [t.model for t in library.tasks],
                            **manifest["likelihood"]["config"])
    assert by_keywords.config() == lik.config()
    assert torch.equal(torch.cat([by_keywords.log_likelihood(t.transitions[:2])
                                  for t in library.tasks]), ll)
