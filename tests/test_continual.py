"""The continual agent: novelty detection on scripted returns, the learning phase's expansion
(existing entries bit for bit, through save and load), and recipes/continual.py end to end on
nav2d with a tiny TD3 budget and a hand-made 2-task library."""

from __future__ import annotations

import dataclasses
import doctest
import functools
import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

import torchrl_bpr.continual as continual
from torchrl_bpr import BeliefConfig, PolicyLibrary, TransitionSignal, envs
from torchrl_bpr.continual import (
    CombinedNoveltyDetector,
    ContinualAgent,
    ContinualConfig,
    LearnedPolicy,
    LikelihoodNoveltyDetector,
    NoveltyDetector,
    PerformanceNoveltyDetector,
    TrainerLearner,
    default_margin,
    evaluate_policy,
    novelty_threshold,
    own_task_returns,
)
from torchrl_bpr.experiments import evaluate_policies, goal_policy, goal_policy_config
from torchrl_bpr.experiments.continual_trials import clears_threshold
from torchrl_bpr.experiments.results import validate_results, without_timings
from torchrl_bpr.presets import get_family, registry
from torchrl_bpr.trainers import TD3Config, collect_mixed_transitions
from torchrl_bpr.trainers.config import derive_seed

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [(10.0, 10.0), (-9.0, 9.0)]
FAR, DUPLICATE, NEAR = {"goal": (0.0, 10.0)}, {"goal": (0.0, 10.3)}, {"goal": (10.5, 10.0)}


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def two_task_library(samples: int = 100) -> PolicyLibrary:
    """Goals (10, 10) and (-9, 9), hand-made policies, GPs on samples under both policies."""
    library = PolicyLibrary(TransitionSignal(2, 2, targets=("reward",)), likelihood="gp",
                            domain="nav2d")
    policies = [goal_policy(g) for g in SOURCES]
    for j, goal in enumerate(SOURCES):
        data = collect_mixed_transitions(functools.partial(envs.make, "nav2d", goal=goal),
                                         policies, samples, exploration_sigma=0.3, seed=j)
        library.expand(f"nav2d-{j}", {"goal": goal}, policies[j], goal_policy_config(), data)
    return library


@pytest.fixture(scope="module")
def library_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("zoo") / "nav2d"
    two_task_library().save(path)
    return path


class ScriptedLearner:
    """Returns the hand-made policy of a goal (the target's own, or a fixed one): no training."""

    def __init__(self, goal=None, eval_return=0.0):
        self.goal = goal
        self.eval_return = eval_return
        self.calls = []

    def __call__(self, make_env, *, seed, out_dir=None):
        goal = self.goal or make_env.keywords["goal"]
        self.calls.append({"goal": make_env.keywords["goal"], "seed": seed, "out_dir": out_dir})
        return LearnedPolicy(goal_policy(goal), goal_policy_config(), frames=0,
                             eval_return=self.eval_return)


def probe(n: int = 64) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        observation=torch.rand(n, 2, generator=g) * 24 - 12,
        action=torch.rand(n, 2, generator=g) * 2 - 1,
        next=TensorDict(reward=-torch.rand(n, 1, generator=g) * 15, batch_size=[n]),
        batch_size=[n],
    )


def states(library: PolicyLibrary, count: int | None = None) -> list:
    return [(t.name, {k: v.clone() for k, v in t.policy.state_dict().items()}, t.model)
            for t in library.tasks[:count]]


def assert_same_entries(a: list, b: list) -> None:
    assert len(a) == len(b)
    for (name_a, pol_a, model_a), (name_b, pol_b, model_b) in zip(a, b):
        assert name_a == name_b
        assert pol_a.keys() == pol_b.keys() and all(torch.equal(pol_a[k], pol_b[k]) for k in pol_a)
        assert model_a.keys() == model_b.keys()
        for k in model_a:
            va, vb = model_a[k], model_b[k]
            assert torch.equal(va, vb) if isinstance(va, torch.Tensor) else va == vb


# -- novelty detection --------------------------------------------------------------------------
def test_novelty_detector_on_a_scripted_return_sequence():
    d = NoveltyDetector(threshold=-316.0, window=2)
    # A near target (one poor first episode), then a far one, as the nav2d measurements.
    flags = [d.update(r) for r in (-242.6, -210.5, -210.5, -952.1, -904.3)]
    # The first poor episode alone does not count; (-210.5 - 952.1) / 2 = -581 < -316 does.
    assert flags == [False, False, False, True, True]
    assert d.window_mean == pytest.approx((-952.1 - 904.3) / 2)
    d.reset()
    assert d.window_mean is None and d.update(-1000.0) is False  # no decision before k episodes
    assert d.update(-1000.0) is True
    one = NoveltyDetector(threshold=50.0, window=1)
    assert [one.update(r) for r in (60.0, 50.0, 49.9)] == [False, False, True]  # strictly below
    for bad in (dict(threshold=0.0, window=0), dict(threshold=float("nan"), window=2)):
        with pytest.raises(ValueError):
            NoveltyDetector(**bad)


def test_threshold_from_the_source_policies_own_returns(library_dir):
    assert novelty_threshold([-65.8, -53.0, -31.1], 250.0) == pytest.approx(-315.8)
    assert novelty_threshold(torch.tensor([95.4, 100.0]), 25.0) == pytest.approx(70.4)
    assert default_margin("nav2d") == 250.0 and default_margin("cartpole") == 25.0
    assert default_margin("nav2d", margin=3.0) == 3.0
    unmeasured = dataclasses.replace(get_family("nav2d"), name="unmeasured", novelty_margin=None)
    assert default_margin(unmeasured, [-40.0, 80.0]) == 20.0
    with pytest.raises(ValueError):
        novelty_threshold([], 1.0)
    library = PolicyLibrary.load(library_dir)
    own = own_task_returns("nav2d", library, episodes=1)
    for j, goal in enumerate(SOURCES):  # nav2d is deterministic: the same as a plain rollout
        ev = evaluate_policy(functools.partial(envs.make, "nav2d", goal=goal), library[j].policy, 1)
        assert own[j].item() == pytest.approx(ev["mean_return"], abs=1e-4)
        assert ev["terminated_rate"] == 1.0
    agent = ContinualAgent("nav2d", library, ScriptedLearner(), threshold_episodes=1,
                          novelty="threshold")
    assert agent.threshold == pytest.approx(own.min().item() - 250.0)


# -- the agent ----------------------------------------------------------------------------------
def test_unknown_target_is_learned_then_reused_and_a_near_duplicate_is_not_relearned(
        library_dir, tmp_path):
    library = PolicyLibrary.load(library_dir)
    learner = ScriptedLearner()
    agent = ContinualAgent("nav2d", library, learner, samples=100, exploration_sigma=0.3,
                           threshold_episodes=1, novelty="threshold", library_dir=tmp_path / "lib",
                           work_dir=tmp_path / "work", log_dir=tmp_path / "logs", seed=3)
    far, dup, near = agent.run([FAR, DUPLICATE, NEAR], episodes=5)

    # The far target: two bad reuse episodes, the learning phase, then the new entry.
    assert far.learned and far.detected_after == 2 and len(learner.calls) == 1
    assert far.returns[:2].max() < agent.threshold < far.returns[2:].min()
    assert [e.segment for e in far.episodes] == [0, 0, 1, 1, 1]
    assert [e.library_size for e in far.episodes] == [2, 2, 3, 3, 3]
    assert far.correct_source == 2 and far.identification_steps <= 5
    assert (far.episodes[-1].policy_index == 2).all()
    alone = evaluate_policy(functools.partial(envs.make, "nav2d", **FAR), goal_policy(FAR["goal"]), 1)
    assert far.returns[-1].item() == pytest.approx(alone["mean_return"], abs=1e-4)
    assert learner.calls[0]["out_dir"] == tmp_path / "work" / "learn-0-0"
    # The near-duplicate and the near target are reused (no learning), from the right entries.
    assert not dup.learned and dup.correct_source == 2 and (dup.episodes[-1].policy_index == 2).all()
    # (this small hand-made GP library takes a few tens of steps on (10.5, 10); the zoo's, 1-2)
    assert not near.learned and near.correct_source == 0 and near.identification_steps < 100
    assert len(learner.calls) == 1 and len(library) == 3
    assert dup.returns.min() > agent.threshold
    # The near target's first episode alone is below the threshold; the k = 2 window is not.
    assert all(e.window_mean is None or e.window_mean > agent.threshold for e in near.episodes)

    # Events: through the torchrl CSV logger and events.jsonl.
    kinds = [(e["event"], e.get("to")) for e in agent.events]
    assert kinds.count(("phase_switch", "learning")) == 1 and kinds.count(("new_entry", None)) == 1
    assert kinds.index(("phase_switch", "learning")) < kinds.index(("new_entry", None)) < kinds.index(
        ("phase_switch", "reuse"))
    lines = (tmp_path / "logs" / "events.jsonl").read_text().splitlines()
    assert [json.loads(x)["event"] for x in lines] == [e["event"] for e in agent.events]
    scalars = tmp_path / "logs" / "continual" / "scalars" / "continual"
    returns_csv = (scalars / "return.csv").read_text().splitlines()
    assert [float(x.split(",")[1]) for x in returns_csv] == pytest.approx(
        torch.cat([far.returns, dup.returns, near.returns]).tolist())
    assert (scalars / "new_entry.csv").read_text().strip() == "2,2.0"
    json.dumps([r.summary() for r in agent.runs], allow_nan=False)


def test_expansion_round_trip_keeps_existing_entries_bit_for_bit(library_dir, tmp_path):
    library = PolicyLibrary.load(library_dir)
    x = probe()
    before = library.likelihood().log_likelihood(x)
    entries = states(library)
    agent = ContinualAgent("nav2d", library, ScriptedLearner(), threshold=-316.0, samples=60,
                           model_samples=40, exploration_sigma=0.3, library_dir=tmp_path / "lib")
    record = agent.learn(FAR, target_index=0)
    assert record["index"] == 2 and record["saved_to"] == str(tmp_path / "lib")
    after = library.likelihood().log_likelihood(x)
    assert after.shape == (64, 3) and torch.equal(after[:, :2], before)
    assert_same_entries(states(library, 2), entries)

    loaded = PolicyLibrary.load(tmp_path / "lib")
    assert loaded.names == ["nav2d-0", "nav2d-1", "nav2d-learned-0"]
    assert torch.equal(loaded.likelihood().log_likelihood(x), after)
    assert_same_entries(states(loaded), states(library))
    new = loaded[2]
    assert new.params == {"goal": [0.0, 10.0]} and new.info["learned"] is True
    assert new.transitions.shape == (60,) and new.info["model_samples"] == 40
    # A second expansion saves again, and the first three entries stay as they were.
    agent.learn({"goal": (9.0, 0.0)}, target_index=1)
    again = PolicyLibrary.load(tmp_path / "lib")
    assert len(again) == 4 and torch.equal(again.likelihood().log_likelihood(x)[:, :3], after)
    assert torch.equal(PolicyLibrary.load(library_dir).likelihood().log_likelihood(x), before)


def test_learning_phases_per_target_are_capped(library_dir):
    bad = ScriptedLearner(goal=(-9.0, -9.0))  # a "new policy" that does not solve the target
    agent = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), bad, threshold=-316.0,
                           samples=60, exploration_sigma=0.3)
    run = agent.run_target(FAR, episodes=4)
    assert len(bad.calls) == 1 and len(run.episodes) == 4 and run.returns.max() < agent.threshold
    agent = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), bad, threshold=-316.0,
                           samples=60, exploration_sigma=0.3, max_learning_phases=2)
    run = agent.run_target(FAR, episodes=5)
    assert len(bad.calls) == 3 and len(run.learning) == 2 and len(agent.library) == 4
    assert [e.segment for e in run.episodes] == [0, 0, 1, 1, 2]


def test_a_new_policy_worse_than_the_reuse_it_replaces_is_discarded(library_dir, tmp_path):
    """A failed training run (its evaluation below the reuse window that started learning) does
    not enter the library; ``admit_worse=True`` is Algorithm 1's unconditional expansion."""
    failed = ScriptedLearner(goal=(-9.0, -9.0), eval_return=-5000.0)
    agent = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), failed, threshold=-316.0,
                           samples=60, exploration_sigma=0.3, library_dir=tmp_path / "lib",
                           log_dir=tmp_path / "logs")
    far, near = agent.run([FAR, NEAR], episodes=4)
    assert len(failed.calls) == 1 and len(agent.library) == 2 and not (tmp_path / "lib").exists()
    assert not far.learned and far.rejected == 1 and far.new_entry is None
    assert far.detected_after == 2 and [e.segment for e in far.episodes] == [0, 0, 1, 1]
    assert all(e.library_size == 2 for e in far.episodes)
    record = far.learning[0]
    assert record["rejected"] and record["index"] is None and record["eval_return"] == -5000.0
    assert record["window_mean"] == pytest.approx(far.returns[:2].mean().item())
    assert far.correct_source in (0, 1)  # the hindsight-best library policy, not a new entry
    summary = far.summary()
    assert summary["learned"] is False and summary["rejected"] == 1
    events = [e["event"] for e in agent.events]
    assert "rejected_entry" in events and "new_entry" not in events
    assert (tmp_path / "logs" / "continual" / "scalars" / "continual"
            / "rejected_policy_eval_return.csv").exists()
    assert not near.learning
    # Phases are counted whether admitted or not: the next one gets its own seed and folder.
    agent.work_dir = tmp_path / "work"
    assert agent.learn(FAR, target_index=0, window_mean=-100.0)["rejected"]
    assert failed.calls[1]["seed"] != failed.calls[0]["seed"]
    assert failed.calls[1]["out_dir"] == tmp_path / "work" / "learn-0-1"
    # Without a window the bar is the library's best policy on the target, measured there.
    record = agent.learn(FAR, target_index=0)
    assert record["rejected"] and record["bar"] == record["library_best_return"] > -5000.0
    blind = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), failed, threshold=-316.0,
                           samples=60, exploration_sigma=0.3, beat_episodes=0)
    record = blind.learn(FAR, target_index=0)  # no window and no measured bar: admitted
    assert record["name"] == "nav2d-learned-0" and record["bar"] is None

    keep = ScriptedLearner(goal=(-9.0, -9.0), eval_return=-5000.0)
    agent = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), keep, threshold=-316.0,
                           samples=60, exploration_sigma=0.3, admit_worse=True)
    far = agent.run_target(FAR, episodes=4)
    assert far.learned and far.rejected == 0 and far.new_entry == 2 and len(agent.library) == 3
    # A learner that does not evaluate (NaN) is admitted.
    unknown = ScriptedLearner(eval_return=float("nan"))
    agent = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), unknown, threshold=-316.0,
                           samples=60, exploration_sigma=0.3)
    assert agent.run_target(FAR, episodes=3).new_entry == 2


def test_the_learning_phase_must_beat_the_library_best_policy_on_the_target(library_dir):
    """The bar is measured, not assumed: each library policy plays ``beat_episodes`` episodes
    on the target, the best mean return (or the window mean, if higher) is the bar, a learner
    that takes ``beat`` is asked to beat it, and a policy at or below it is discarded."""
    class BeatLearner(ScriptedLearner):
        def __call__(self, make_env, *, seed, out_dir=None, beat=None):
            self.beat = beat
            return super().__call__(make_env, seed=seed, out_dir=out_dir)

    library = PolicyLibrary.load(library_dir)
    agent = ContinualAgent("nav2d", library, BeatLearner(eval_return=-1.0), threshold=-316.0,
                           samples=60, exploration_sigma=0.3, beat_episodes=2)
    expected = evaluate_policies("nav2d", [FAR], library, episodes=2, gamma=agent.gamma,
                                 seed=derive_seed(agent.seed, "beat", 0, 0))["returns"][0]
    record = agent.learn(FAR, target_index=0, window_mean=-2000.0)
    assert record["library_best_return"] == pytest.approx(expected.mean(-1).max().item())
    assert record["library_best_policy"] == int(expected.mean(-1).argmax())
    assert agent.learner.beat == record["bar"] == record["library_best_return"]
    assert record["beats_bar"] and record["learned"] and record["index"] == 2
    # A window mean above the library's best is the bar; a policy equal to it is not better.
    high = record["library_best_return"] + 5.0
    agent = ContinualAgent("nav2d", PolicyLibrary.load(library_dir),
                           BeatLearner(eval_return=high), threshold=-316.0, samples=60,
                           exploration_sigma=0.3, beat_episodes=2)
    record = agent.learn(FAR, target_index=0, window_mean=high)
    assert record["bar"] == high and record["beats_bar"] is False and record["rejected"]
    # A learner without ``beat`` is called as before; the bar still decides.
    plain = ScriptedLearner(eval_return=-1.0)
    agent = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), plain, threshold=-316.0,
                           samples=60, exploration_sigma=0.3)
    assert agent.learn(FAR, target_index=0)["learned"] and set(plain.calls[0]) == {
        "goal", "seed", "out_dir"}
    with pytest.raises(ValueError, match="beat_episodes"):
        ContinualConfig(beat_episodes=-1)


def test_trainer_learner_beat_rule():
    from torchrl_bpr.continual.learner import _solves_and_beats
    assert _solves_and_beats(None, -10.0, {"mean_return": -9.0})
    assert not _solves_and_beats(None, -10.0, {"mean_return": -10.0})
    assert not _solves_and_beats(lambda ev: False, -10.0, {"mean_return": 0.0})
    assert _solves_and_beats(lambda ev: True, -10.0, {"mean_return": 0.0})


@pytest.mark.slow
def test_trainer_learner_trains_on_until_it_beats_the_bar(tmp_path):
    cfg = TD3Config(total_frames=200, init_random_frames=100, frames_per_batch=100,
                    checkpoint_every=100, batch_size=16, num_cells=(8,), eval_every=200,
                    eval_episodes=1, eval_max_steps=20)
    make_env = functools.partial(envs.make, "nav2d", goal=(1.0, 1.0))
    learner = TrainerLearner(cfg, solved=lambda ev: True, max_frames=400, eval_episodes=1)
    out = learner(make_env, seed=1, out_dir=tmp_path, beat=1e9)  # a bar nothing beats
    assert out.frames == 400 and out.solved is False
    assert (tmp_path / "best_policy.pt").is_file()  # the best-evaluated checkpoint is kept


@pytest.mark.slow
def test_trainer_learner_trains_on_until_solved():
    cfg = TD3Config(total_frames=200, init_random_frames=100, frames_per_batch=100,
                    checkpoint_every=100, batch_size=16, num_cells=(8,), eval_every=200,
                    eval_episodes=1, eval_max_steps=20)
    make_env = functools.partial(envs.make, "nav2d", goal=(1.0, 1.0))
    never = TrainerLearner(cfg, solved=lambda ev: False, max_frames=400, eval_episodes=1)
    out = never(make_env, seed=1)
    assert out.frames == 400 and out.solved is False and out.policy_config["num_cells"] == [8]
    once = TrainerLearner(cfg, solved=lambda ev: True, max_frames=400, eval_episodes=1)(
        make_env, seed=1)
    assert once.frames == 200 and once.solved is True
    assert TrainerLearner(cfg, eval_episodes=1).algo == "td3"


def test_trainer_learner_reports_training_time_summed_over_resumes(tmp_path):
    """A continual run restarted from its checkpoints reports what its learning phase cost,
    not the seconds of the resumed call (which only reloads the finished run)."""
    cfg = TD3Config(total_frames=200, init_random_frames=100, frames_per_batch=100,
                    checkpoint_every=100, batch_size=16, num_cells=(8,), eval_every=200,
                    eval_episodes=1, eval_max_steps=20)
    make_env = functools.partial(envs.make, "nav2d", goal=(1.0, 1.0))
    learner = TrainerLearner(cfg, eval_episodes=1)
    first = learner(make_env, seed=1, out_dir=tmp_path)
    again = learner(make_env, seed=1, out_dir=tmp_path)
    assert first.wall_seconds > 0 and again.frames == first.frames == 200
    assert again.wall_seconds == pytest.approx(first.wall_seconds)


# -- the recipe ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_recipe_end_to_end_on_nav2d(library_dir, tmp_path):
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([[0, 10]]))
    out = tmp_path / "out"
    results = load_recipe("continual").main([
        "--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets),
        "--out", str(out), "--trials", "1", "--episodes", "3", "--smoke", "--frames", "400",
        "--admit-worse", "--novelty", "threshold", "--quiet"])  # a 400-frame policy is worse
    # than reuse: keep it anyway
    on_disk = json.loads((out / "results.json").read_text())
    validate_results(on_disk, required_methods=["ours", "bpr", "scratch"])
    assert on_disk["recipe"] == "continual" and on_disk["targets"] == [[0.0, 10.0]]
    methods = on_disk["methods"]
    assert {"ours_fixed", "oracle_fixed"} <= set(methods)
    for name in ("ours", "bpr", "scratch"):
        assert len(methods[name]["per_episode_mean"]) == 3 and "final_return" in methods[name]
    # Plain BPR with the fixed library stays far below the threshold: negative transfer.
    assert methods["bpr"]["final_return"] < on_disk["threshold"]
    assert on_disk["threshold"] == pytest.approx(min(on_disk["own_task_returns"]) - 250.0)
    run = on_disk["runs"][0]
    assert run["learned"] and run["detected_after"] == 2 and run["library_size_after"] == 3
    assert run["learning"][0]["frames"] == 400
    assert methods["scratch"]["training"][0]["frames"] == 400
    assert on_disk["per_target"][0]["learned_rate"] == 1.0
    assert on_disk["replay"]["per_target"][0]["learned_entry"] == [2]
    assert results["config"]["trainer"]["num_cells"] == [16] and results["config"]["admit_worse"]
    grown = PolicyLibrary.load(out / "libraries" / "trial-0")
    source = PolicyLibrary.load(library_dir)
    x = probe()
    assert torch.equal(grown.likelihood().log_likelihood(x)[:, :2],
                       source.likelihood().log_likelihood(x))
    assert (out / "logs" / "trial-0" / "events.jsonl").is_file()
    assert len((out / "logs" / "trial-0" / "continual" / "scalars" / "continual" / "return.csv")
               .read_text().splitlines()) == 3
    if importlib.util.find_spec("matplotlib") is not None:
        assert (out / "returns.png").is_file()


@pytest.mark.slow
def test_recipe_without_scratch(library_dir, tmp_path):
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([[0, 10]]))
    out = tmp_path / "out"
    load_recipe("continual").main([
        "--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets),
        "--out", str(out), "--trials", "1", "--episodes", "3", "--smoke", "--frames", "400",
        "--no-scratch", "--no-plots", "--quiet"])
    on_disk = json.loads((out / "results.json").read_text())
    validate_results(on_disk, required_methods=["ours", "bpr"])
    assert "scratch" not in on_disk["methods"] and on_disk["config"]["scratch"] is False
    assert "scratch_final" not in on_disk["per_target"][0]
    assert not (out / "work" / "seed-0" / "trial-0" / "scratch-0").exists()
    # The agent still learns, but its 400-frame policy is worse than the reuse episodes that
    # started learning, so it is discarded (the default) and the library stays as it was.
    run = on_disk["runs"][0]
    assert run["learning"] and not run["learned"] and run["rejected"] == 1
    assert run["learning"][0]["eval_return"] < run["learning"][0]["window_mean"]
    assert run["library_size_after"] == 2 and on_disk["replay"]["per_target"][0]["learned_entry"] == [None]
    assert on_disk["methods"]["ours"]["rejected_rate"] == 1.0 and not on_disk["config"]["admit_worse"]
    spec = importlib.util.spec_from_file_location("make_results", ROOT / "docs" / "make_results.py")
    make_results = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_results)
    page = make_results.continual_section([{**on_disk, "_dir": "x"}])
    assert any("not run" in line for line in page)
    assert any("100% of runs (100% discarded the new policy)" in line for line in page)


@pytest.mark.slow
def test_continual_trials_in_worker_processes_give_the_serial_results(library_dir, tmp_path):
    """Each trial depends on its index alone: two trials in two processes give the numbers of
    the same two trials in this process."""
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([[0, 10]]))
    common = ["--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets),
              "--trials", "2", "--episodes", "3", "--smoke", "--frames", "400", "--no-scratch",
              "--no-plots", "--quiet", "--novelty", "threshold"]
    recipe = load_recipe("continual")
    serial = recipe.main([*common, "--out", str(tmp_path / "serial")])
    parallel = recipe.main([*common, "--out", str(tmp_path / "parallel"), "--workers", "2"])
    assert parallel["config"]["workers"] == 2 and serial["config"]["workers"] == 1
    assert without_timings(parallel["methods"]) == without_timings(serial["methods"])
    for a, b in zip(serial["runs"], parallel["runs"]):
        assert a["returns"] == b["returns"] and a["learning"][0]["eval_return"] == \
            b["learning"][0]["eval_return"]


@pytest.mark.slow
def test_recipe_trains_on_until_the_threshold_where_the_domain_has_no_solved_rule(
        library_dir, tmp_path, monkeypatch, capsys):
    """Ant and Humanoid have no solved rule: with --max-frames above --frames, a learning phase
    trains on until its policy clears the novelty threshold (a 400-frame policy does not)."""
    recipe = load_recipe("continual")
    unsolved = dataclasses.replace(get_family("nav2d"), solved=None)
    monkeypatch.setitem(registry._FAMILIES, "nav2d", unsolved)
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([[0, 10]]))
    out = tmp_path / "out"
    on_disk = recipe.main([
        "--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets),
        "--out", str(out), "--trials", "1", "--episodes", "3", "--smoke", "--frames", "400",
        "--max-frames", "800", "--no-scratch", "--no-plots", "--novelty", "threshold",
        "--quiet"])
    phase = on_disk["runs"][0]["learning"][0]
    assert phase["trained_frames"] == 800 and phase["solved"] is False
    assert phase["frames"] in (400, 600, 800)  # the best-evaluated checkpoint is kept
    # said once, before any training: --frames 400 is extended up to --max-frames 800
    err = capsys.readouterr().err
    assert err.count("warning: each new policy trains --frames 400") == 1, err
    assert "--max-frames 800" in err
    assert phase["eval_return"] < on_disk["threshold"]
    assert clears_threshold(-10.0, {"mean_return": -10.0})
    assert not clears_threshold(-10.0, {"mean_return": -10.5})


def test_docstring_examples():
    result = doctest.testmod(continual, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


if __name__ == "__main__":
    pytest.main([__file__, "-q"])


# -- the settings -------------------------------------------------------------------------------
def test_continual_config_round_trips_and_refuses_unknown_keys():
    config = ContinualConfig(threshold=-316.0, window=3, samples=60, model_samples=40,
                             admit_worse=True, belief=BeliefConfig(evidence_cap=50.0))
    data = json.loads(json.dumps(config.to_dict()))
    assert ContinualConfig.from_dict(data) == config
    assert ContinualConfig.from_dict({}) == ContinualConfig()
    with pytest.raises(ValueError, match=r"unknown ContinualConfig keys \['windwo'\]; the "
                                         r"allowed keys are \[.*'window'.*\]"):
        ContinualConfig.from_dict({"windwo": 3})
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.window = 4
    kwargs = {"floor": 0.01}
    kept = ContinualConfig(belief_kwargs=kwargs)  # the former form of belief=
    kwargs["floor"] = 0.5  # the caller's dict is not the config's
    assert kept.belief == BeliefConfig(floor=0.01) and "belief_kwargs" not in kept.to_dict()
    assert kept.to_dict()["belief"]["floor"] == 0.01
    # a record of the former form reads as the same settings; both forms at once are refused
    old = {**kept.to_dict(), "belief_kwargs": {"floor": 0.01}}
    del old["belief"]
    assert ContinualConfig.from_dict(old) == kept
    with pytest.raises(TypeError, match="not both"):
        ContinualConfig(belief=BeliefConfig(floor=0.1), belief_kwargs={"floor": 0.2})
    for bad, match in [(dict(samples=0), "samples"), (dict(window=2.5), "window"),
                       (dict(episodes=0), "episodes")]:
        with pytest.raises(ValueError, match=match):
            ContinualConfig(**bad)


def test_agent_takes_its_settings_as_config_or_keywords(library_dir):
    library = PolicyLibrary.load(library_dir)
    settings = dict(threshold=-316.0, window=3, samples=60, exploration_sigma=0.3, seed=4,
                    max_learning_phases=0, episodes=2, hindsight_episodes=0)
    by_keywords = ContinualAgent("nav2d", library, ScriptedLearner(), **settings)
    by_config = ContinualAgent("nav2d", library, ScriptedLearner(),
                               config=ContinualConfig(**settings))
    assert by_keywords.config() == by_config.config() == ContinualConfig(**settings)
    assert (by_config.window, by_config.samples, by_config.gamma) == (3, 60, 0.99)
    assert by_config.seed == 4
    hparams = by_config.hparams()
    assert hparams["domain"] == "nav2d" and hparams["learner"] == "ScriptedLearner"
    assert {k: hparams[k] for k in ContinualConfig.field_names()} == by_config.config().to_dict()
    runs = by_config.run([NEAR])  # episodes from the config
    assert len(runs[0].episodes) == 2 and not runs[0].learned
    with pytest.raises(TypeError, match=r"pass \['window'\] inside config=, or"):
        ContinualAgent("nav2d", library, ScriptedLearner(), config=ContinualConfig(), window=3)
    with pytest.raises(TypeError, match="windwo"):
        ContinualAgent("nav2d", library, ScriptedLearner(), windwo=3)


def test_agent_config_holds_the_threshold_it_derived(library_dir):
    library = PolicyLibrary.load(library_dir)
    agent = ContinualAgent("nav2d", library, ScriptedLearner(), threshold_episodes=1,
                          novelty="threshold")
    config = agent.config()
    assert config.margin == 250.0 and config.threshold == agent.threshold
    assert config.threshold == pytest.approx(agent.own_returns.min().item() - 250.0)
    again = ContinualAgent("nav2d", library, ScriptedLearner(), config=config)
    assert again.own_returns is None and again.config() == config


# -- the performance novelty test ---------------------------------------------------------------
def test_performance_detector_skips_the_burn_in_and_fires_below_the_source_bound():
    d = PerformanceNoveltyDetector([-60.0, -40.0], [2.0, 0.0], z=2.0, spread=10.0, window=2,
                                   burn_in=1)
    bounds = d.bounds.tolist()
    assert bounds == pytest.approx([-60.0 - 2.0 * (4.0 + 100.0) ** 0.5, -60.0])
    # The first episode (the belief settling) is not tested, however bad.
    assert [d.update(r, source=0) for r in (-5000.0, -61.0, -62.0, -58.0)] == [False] * 4
    assert d.window_mean == pytest.approx(-60.0)
    assert d.update(-150.0, source=0)  # window (-58, -150): below source 0's bound
    # Each episode is held to the source it settled on: -65 is fine for 0, not for 1.
    d.reset()
    assert [d.update(r, source=1) for r in (-900.0, -65.0, -65.0)] == [False, False, True]
    assert d.threshold == pytest.approx(-60.0)
    d.reset()  # a window of mixed sources: the mean of their bounds
    for r, j in ((-900.0, 0), (-50.0, 0), (-50.0, 1)):
        d.update(r, source=j)
    assert d.threshold == pytest.approx(sum(bounds) / 2)
    # Quiet above the bounds, for a long phase.
    d.reset()
    assert not any(d.update(-41.0, source=1) for _ in range(20))
    with pytest.raises(ValueError, match="source must be a library index"):
        d.update(-41.0, source=2)
    with pytest.raises(ValueError, match="source must be a library index"):
        d.update(-41.0)
    for bad, match in [(dict(z=-1.0), "z must"), (dict(z=1.0, burn_in=-1), "burn_in"),
                       (dict(z=1.0, window=0), "window"), (dict(z=1.0, spread=float("nan")),
                                                          "spread")]:
        with pytest.raises(ValueError, match=match):
            PerformanceNoveltyDetector([0.0], [1.0], **bad)
    with pytest.raises(ValueError, match="same n"):
        PerformanceNoveltyDetector([0.0, 1.0], [1.0], z=1.0)


def test_performance_detector_thresholds_come_from_the_source_returns_only():
    g = torch.Generator().manual_seed(0)
    own = torch.stack([100.0 + 3.0 * torch.randn(40, generator=g),
                       80.0 + 1.0 * torch.randn(40, generator=g)]).double()
    table = torch.tensor([[100.0, 20.0], [30.0, 80.0]])
    d = PerformanceNoveltyDetector.from_source_returns(own, table, quantile=0.05)
    assert d.spread == pytest.approx(0.1 * 80.0)  # BPR's auto eps_U of the source table
    assert d.mean.tolist() == pytest.approx(own.mean(-1).tolist())
    assert d.std.tolist() == pytest.approx(own.std(-1, unbiased=False).tolist())
    scale = (d.std.square() + d.spread ** 2).sqrt()[:, None]
    empirical = -float(((own - d.mean[:, None]) / scale).reshape(-1).quantile(0.05))
    assert d.derivation["z_empirical"] == pytest.approx(empirical)
    assert d.z == pytest.approx(max(empirical, continual.gaussian_quantile(0.05)))
    assert d.derivation["z_from"] in ("empirical", "gaussian")
    # A heavy lower tail in the source episodes (crashes) moves z beyond the Gaussian's.
    crashes = own.clone()
    crashes[0, :8] = 0.0
    heavy = PerformanceNoveltyDetector.from_source_returns(crashes, table)
    assert heavy.derivation["z_from"] == "empirical" and heavy.z > d.z
    # Deterministic sources (nav2d): no own spread, z falls back to the Gaussian quantile.
    flat = PerformanceNoveltyDetector.from_source_returns(
        torch.full((2, 5), -50.0), torch.tensor([[-50.0, -900.0], [-800.0, -50.0]]))
    assert flat.z == pytest.approx(1.6448536) and flat.spread == pytest.approx(85.0)
    # Target returns never enter: playing episodes changes no threshold.
    before = (d.bounds.clone(), d.z, d.spread)
    for r in (-1e6, 1e6, 0.0, 50.0):
        d.update(r, source=0)
    assert torch.equal(d.bounds, before[0]) and (d.z, d.spread) == before[1:]
    d.add_source(torch.tensor([60.0, 62.0]))  # a learned entry: its own-task statistics
    assert d.mean.numel() == 3 and d.bounds[2] == pytest.approx(61.0 - d.z * (1 + 64.0) ** 0.5)
    json.dumps(d.record(), allow_nan=False)
    with pytest.raises(ValueError, match="performance must be"):
        PerformanceNoveltyDetector.from_source_returns(own, table[:1])
    with pytest.raises(ValueError, match="episodes >= 2"):
        PerformanceNoveltyDetector.from_source_returns(own[:, :1], table)


def test_performance_detector_of_a_library_reads_only_its_sources(library_dir, monkeypatch):
    library = PolicyLibrary.load(library_dir)
    where = sys.modules[continual.performance_detector.__module__]

    seen = []
    real = where.performance_model
    monkeypatch.setattr(where, "performance_model",
                        lambda domain, lib, **kw: seen.append([t.params for t in lib.tasks])
                        or real(domain, lib, **kw))
    d = continual.performance_detector("nav2d", library, episodes=3)
    assert seen == [[t.params for t in library.tasks]]  # the source tasks, nothing else
    own = own_task_returns("nav2d", library, episodes=1)
    assert d.mean.tolist() == pytest.approx(own.tolist(), abs=1e-3)  # nav2d is deterministic
    assert (d.bounds < d.mean).all() and d.derivation["performance_episodes"] == 3


def test_agent_with_the_performance_test_learns_far_not_near(library_dir, tmp_path):
    library = PolicyLibrary.load(library_dir)
    learner = ScriptedLearner()
    agent = ContinualAgent("nav2d", library, learner, samples=100, exploration_sigma=0.3,
                           novelty_episodes=2, seed=3, hindsight_episodes=0)
    assert agent.config().novelty == "performance" and agent.config().threshold is None
    far, near = agent.run([FAR, NEAR], episodes=5)
    assert far.learned and far.detected_after == 3  # burn-in, then a k = 2 window
    assert len(agent.detector.mean) == 3  # the new entry's own-task statistics
    assert not near.learned
    assert agent.hparams()["novelty_detector"]["kind"] == "performance"
    config = ContinualConfig(novelty="performance", burn_in=2, novelty_quantile=0.1)
    assert ContinualConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert ContinualConfig(threshold=-316.0).novelty == "threshold"
    assert ContinualConfig().novelty == "performance"
    for bad, match in [(dict(novelty="performance", margin=3.0), "settings of novelty"),
                       (dict(novelty="bogus"), "novelty must"), (dict(burn_in=-1), "burn_in"),
                       (dict(novelty_quantile=0.7), "novelty_quantile")]:
        with pytest.raises(ValueError, match=match):
            ContinualConfig(**bad)


# -- the likelihood novelty test ----------------------------------------------------------------
def test_likelihood_detector_bounds_come_from_the_source_episodes():
    own = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [10.0] * 6])
    table = torch.tensor([[3.5, -60.5], [-25.0, 10.0]])  # [source task, model]
    d = LikelihoodNoveltyDetector.from_source_log_likelihoods(own, table, quantile=0.25,
                                                              margin_fraction=0.1, window=2,
                                                              burn_in=1)
    # source 0's window means 1.5 ... 5.5: their 0.25-quantile is 2.5; source 1's is 10.
    assert d.low.tolist() == pytest.approx([2.5, 10.0])
    # the nearest other model costs source 0's episodes 64 nats a step, source 1's 35
    assert d.derivation["nearest_gaps"] == pytest.approx([64.0, 35.0])
    assert d.margin == pytest.approx(3.5)
    assert d.bounds.tolist() == pytest.approx([-1.0, 6.5])
    # the burn-in is not tested; each window is held to its settled sources' bounds
    assert [d.update(0.0, source=1, log_likelihood=x) for x in (-99.0, 7.0, 6.5, 5.0)] == [
        False, False, False, True]
    assert d.window_log_likelihood == pytest.approx(5.75) and d.threshold == pytest.approx(6.5)
    d.reset()
    assert not any(d.update(0.0, source=0, log_likelihood=-0.9) for _ in range(10))
    d.reset()
    for x, j in ((0.0, 0), (0.0, 0), (0.0, 1)):
        d.update(-1.0, source=j, log_likelihood=x)
    assert d.threshold == pytest.approx((-1.0 + 6.5) / 2) and d.window_mean == -1.0
    # the target's numbers never move a bound; a learned entry's come from its own episodes
    assert d.bounds.tolist() == pytest.approx([-1.0, 6.5])
    d.add_source([7.0, 9.0, 7.0, 9.0, 7.0])  # window means all 8.0
    assert d.num_sources == 3 and d.bounds[2] == pytest.approx(8.0 - 3.5)
    json.dumps(d.record(), allow_nan=False)
    assert d.record()["quantile"] == 0.25 and d.record()["bounds"][2] == pytest.approx(4.5)
    # without a table (or with one source) there is no margin
    assert LikelihoodNoveltyDetector.from_source_log_likelihoods(own[:1], table[:1, :1]).margin == 0
    halfway = LikelihoodNoveltyDetector.from_source_log_likelihoods(own, table)  # the default
    assert halfway.margin == pytest.approx(17.5) and halfway.record()["margin_fraction"] == 0.5
    with pytest.raises(ValueError, match="mean log-likelihood"):
        d.update(0.0, source=0)
    with pytest.raises(ValueError, match="source must be a library index"):
        d.update(0.0, source=3, log_likelihood=1.0)
    with pytest.raises(ValueError, match="episodes >= max"):
        LikelihoodNoveltyDetector.from_source_log_likelihoods(own[:, :1])
    with pytest.raises(ValueError, match="margin"):
        LikelihoodNoveltyDetector([0.0], margin=-1.0)
    # the combined test: either of the two
    p = PerformanceNoveltyDetector([-60.0, -40.0], [0.0, 0.0], z=2.0, spread=10.0)
    both = CombinedNoveltyDetector(p, LikelihoodNoveltyDetector(d.low[:2], margin=d.margin))
    flags = [both.update(r, source=1, log_likelihood=x)
             for r, x in ((-900.0, -99.0), (-41.0, 7.0), (-41.0, 5.0), (-90.0, 9.0))]
    assert flags == [False, False, True, True] and both.reason().startswith("performance")
    assert both.threshold == p.threshold and both.window_mean == p.window_mean
    with pytest.raises(ValueError, match="share window and burn_in"):
        CombinedNoveltyDetector(p, LikelihoodNoveltyDetector([0.0, 0.0], margin=0.0, burn_in=0))


def test_agent_passes_the_settled_sources_log_likelihood_to_the_test(library_dir):
    library = PolicyLibrary.load(library_dir)
    seen = []

    class Recorded(LikelihoodNoveltyDetector):
        def update(self, episode_return, source=None, log_likelihood=None):
            seen.append((episode_return, source, log_likelihood))
            return super().update(episode_return, source=source, log_likelihood=log_likelihood)

    own = continual.own_task_log_likelihoods("nav2d", library, episodes=2)
    assert own["log_likelihood"].shape == (2, 2, 2)
    statistic = torch.stack([own["log_likelihood"][j, :, j] for j in range(2)])
    # each source's own model explains its own task better than the other model does
    assert (statistic.mean(-1) > own["log_likelihood"].mean(1).flip(-1).diagonal()).all()
    detector = Recorded.from_source_log_likelihoods(statistic, own["log_likelihood"].mean(1),
                                                    window=2)
    agent = ContinualAgent("nav2d", library, ScriptedLearner(), novelty="likelihood",
                           detector=detector, max_learning_phases=0, hindsight_episodes=0)
    far, near = agent.run([FAR, NEAR], episodes=4)
    assert len(seen) == 8
    for (ret, source, x), e in zip(seen, far.episodes + near.episodes):
        assert e.log_likelihood.shape == (e.length, 2) and ret == e.ret
        assert source == int(e.belief[-1].argmax())
        assert x == float(e.log_likelihood[:, source].mean())
    bounds = agent.detector.bounds
    # the far target's transitions lie far below the settled model's own level, the near's not
    assert all(x < bounds[j] for _, j, x in seen[1:4])
    assert all(x > bounds[j] for _, j, x in seen[5:])


def test_agent_with_the_likelihood_test_learns_far_not_near(library_dir):
    library = PolicyLibrary.load(library_dir)
    agent = ContinualAgent("nav2d", library, ScriptedLearner(), samples=100,
                           exploration_sigma=0.3, novelty="likelihood", novelty_episodes=2,
                           seed=3, hindsight_episodes=0)
    assert isinstance(agent.detector, LikelihoodNoveltyDetector)
    far, near = agent.run([FAR, NEAR], episodes=5)
    assert far.learned and far.detected_after == 3 and not near.learned
    assert agent.detector.num_sources == 3  # the new entry's own-task bound
    assert agent.detector.bounds[2] < agent.detector.low[2]
    assert agent.hparams()["novelty_detector"]["kind"] == "likelihood"
    switch = next(e for e in agent.events if e["event"] == "phase_switch")
    assert "log-likelihood" in switch["reason"]
    combined = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), ScriptedLearner(),
                              samples=100, exploration_sigma=0.3, novelty="combined",
                              novelty_episodes=2, seed=3, hindsight_episodes=0)
    assert combined.run([FAR], episodes=5)[0].learned
    assert combined.detector.num_sources == 3 == combined.detector.performance.num_sources
    for bad in (dict(novelty="likelihood", margin=3.0), dict(novelty="combined", threshold=1.0)):
        with pytest.raises(ValueError, match="settings of novelty"):
            ContinualConfig(**bad)


def test_recipe_detect_only_reports_each_detector(library_dir, tmp_path):
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([[0, 10], [10.5, 10]]))
    out = tmp_path / "out"
    on_disk = load_recipe("continual").main([
        "--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets),
        "--out", str(out), "--trials", "2", "--episodes", "4", "--smoke", "--detect-only",
        "--novelty-episodes", "2", "--quiet"])
    assert json.loads((out / "results.json").read_text()) == on_disk
    validate_results(on_disk, required_methods=["reuse"])
    assert on_disk["mode"] == "detect_only" and on_disk["config"]["novelty"] == "performance"
    assert set(on_disk["novelty"]) == {"threshold", "performance", "likelihood", "combined"}
    assert on_disk["novelty"]["performance"]["how"].endswith("source data only")
    assert on_disk["novelty"]["likelihood"]["how"].endswith("source data only")
    far, near = on_disk["per_target"]
    assert far["detected_after"] == {"threshold": [2, 2], "performance": [3, 3],
                                     "likelihood": [3, 3], "combined": [3, 3]}
    assert near["detected_after"] == {name: [None, None] for name in on_disk["novelty"]}
    # The likelihood test's statistic per episode: far below the sources' own level on the far
    # target, once the belief has settled
    bounds = on_disk["novelty"]["likelihood"]["bounds"]
    for t, novel in ((far, True), (near, False)):
        for sources, stats in zip(t["settled_source"], t["settled_log_likelihood"]):
            assert len(stats) == 4 and all(isinstance(x, float) for x in stats)
            assert all((x < bounds[j]) == novel for x, j in zip(stats[1:], sources[1:]))
    assert on_disk["detection"]["performance"] == {"learning_phases": 2, "runs": 4, "rate": 0.5,
                                                   "detected_after": [3, 3]}
    assert not (out / "libraries").exists()


def test_recipe_novelty_flags(library_dir, tmp_path):
    recipe = load_recipe("continual")
    base = ["--domain", "nav2d", "--library", str(library_dir), "--out", str(tmp_path / "o")]
    assert recipe.parse_args(base).novelty == "performance"
    assert recipe.parse_args([*base, "--margin", "100"]).novelty == "threshold"
    assert recipe.parse_args([*base, "--targets", "near"]).targets == "near"
    for test in ("likelihood", "combined"):
        assert recipe.parse_args([*base, "--novelty", test]).novelty == test
    for bad in (["--novelty", "performance", "--threshold", "-3"], ["--novelty", "x"],
                ["--novelty", "likelihood", "--margin", "3"],
                ["--episodes", "2"], ["--novelty-quantile", "0.5"]):
        with pytest.raises(SystemExit):
            recipe.parse_args([*base, *bad])
    assert recipe.family_targets("nav2d", "far")[0] == [dict(t) for t in
                                                        get_family("nav2d").far_targets]


@pytest.mark.slow
def test_recipe_runs_accumulate_trial_by_trial(library_dir, tmp_path):
    """Each finished trial is stored as it ends: a rerun with --trials 2 into the same --out
    runs only trial 1 and gives the numbers of a 2-trial run in one go; other settings are
    refused before any work."""
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([[0, 10]]))
    common = ["--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets),
              "--episodes", "3", "--smoke", "--frames", "400", "--no-scratch", "--no-plots",
              "--quiet", "--novelty", "threshold"]
    recipe = load_recipe("continual")
    out = tmp_path / "grown"
    first = recipe.main([*common, "--trials", "1", "--out", str(out)])
    stored = out / "trials" / "trial-0.pt"
    written = stored.stat().st_mtime_ns
    both = recipe.main([*common, "--trials", "2", "--out", str(out)])
    assert stored.stat().st_mtime_ns == written  # loaded, not run again
    assert sorted(p.name for p in (out / "trials").iterdir()) == [
        "settings.json", "trial-0.pt", "trial-1.pt"]
    assert both["runs"][0]["returns"] == first["runs"][0]["returns"]
    at_once = recipe.main([*common, "--trials", "2", "--out", str(tmp_path / "at-once")])
    assert without_timings(both["methods"]) == without_timings(at_once["methods"])
    assert [r["returns"] for r in both["runs"]] == [r["returns"] for r in at_once["runs"]]
    with pytest.raises(ValueError, match=r"holds trials of other settings \(settings\.episodes"):
        recipe.main([*(("4" if a == "3" else a) for a in common), "--trials", "2",
                     "--out", str(out)])


def test_the_learners_logger_leaves_the_trial_settings_alone(library_dir, monkeypatch):
    """TrainerLearner.logger reaches the trainer, and the trials' settings (what a rerun
    compares) do not depend on it: a logger changes no result."""
    from torchrl_bpr.experiments.continual_trials import trial_settings

    calls = []
    monkeypatch.setattr(continual.learner, "train_until_solved",
                        lambda *a, **k: calls.append(k["logger"]) or (_ for _ in ()).throw(
                            RuntimeError("stop")))
    cfg = TD3Config(total_frames=200, frames_per_batch=100)
    learner = TrainerLearner(cfg, logger="wandb")
    with pytest.raises(RuntimeError, match="stop"):
        learner(None, seed=0, out_dir="unused")
    assert calls == ["wandb"]
    settings = ContinualConfig(episodes=3)
    with_logger, plain = (trial_settings("nav2d", library_dir, [[0, 10]], lrn, settings,
                                         scratch=False, detector=None)
                          for lrn in (learner, dataclasses.replace(learner, logger=None)))
    assert with_logger == plain and learner.logger == "wandb"


@pytest.mark.slow
def test_recipe_logs_the_agent_and_its_learner_to_the_logger_flag(library_dir, tmp_path,
                                                                  stand_in_logger):
    made = stand_in_logger
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([[0, 10]]))
    out = tmp_path / "out"
    argv = ["--domain", "nav2d", "--library", str(library_dir), "--targets", str(targets),
            "--out", str(out), "--trials", "1", "--episodes", "3", "--smoke", "--frames", "400",
            "--admit-worse", "--novelty", "threshold", "--no-scratch", "--no-plots", "--quiet"]
    first = load_recipe("continual").main([*argv, "--logger", "tensorboard"])
    assert first["runs"][0]["learned"]
    agent_log = out / "logs" / "trial-0"
    assert ("tensorboard", agent_log) in made
    assert len((agent_log / "fake-tensorboard" / "scalars" / "continual" / "return.csv")
               .read_text().splitlines()) == 3
    assert not (agent_log / "continual").exists()  # not the default CSV logger
    trainer_logs = [p for kind, p in made if p != agent_log]
    assert len(trainer_logs) == 1 and list((trainer_logs[0] / "fake-tensorboard").rglob("*.csv"))
    # the finished trial is the same with another logger: a rerun loads it
    again = load_recipe("continual").main(argv)
    assert again["runs"][0]["returns"] == first["runs"][0]["returns"]


def test_a_learner_that_takes_init_policy_gets_the_library_best_policy(library_dir):
    """The warm start's weights are those of the library policy that measured best on the
    target (``library_best_policy``); the record says whether the learner started from it."""
    class WarmLearner(ScriptedLearner):
        def __call__(self, make_env, *, seed, out_dir=None, beat=None, init_policy=None):
            self.init_policy = init_policy
            learned = super().__call__(make_env, seed=seed, out_dir=out_dir)
            learned.warm_started = init_policy is not None
            return learned

    library = PolicyLibrary.load(library_dir)
    learner = WarmLearner(eval_return=-1.0)
    agent = ContinualAgent("nav2d", library, learner, threshold=-316.0, samples=60,
                           exploration_sigma=0.3, beat_episodes=2)
    record = agent.learn(FAR, target_index=0)
    assert learner.init_policy is library.policies[record["library_best_policy"]]
    assert record["warm_started"] is True
    # with no measured bar there is no best policy to start from
    blind = ContinualAgent("nav2d", PolicyLibrary.load(library_dir), WarmLearner(eval_return=-1.0),
                           threshold=-316.0, samples=60, exploration_sigma=0.3, beat_episodes=0)
    assert blind.learn(FAR, target_index=0)["warm_started"] is False
    assert blind.learner.init_policy is None


def test_trainer_learner_warm_starts_only_when_asked(monkeypatch):
    from torchrl_bpr.continual import learner as learner_module
    from torchrl_bpr.trainers import DQNConfig
    seen = []

    def fake_train_until_solved(make_env, config, **kwargs):
        seen.append(kwargs["init_policy"])
        result = type("R", (), {"policy": None, "policy_config": {}, "frames": 0,
                                "wall_seconds": 0.0, "history": []})()
        return result, {"mean_return": 1.0, "solved": None}

    monkeypatch.setattr(learner_module, "train_until_solved", fake_train_until_solved)
    policy = object()
    cold = learner_module.TrainerLearner(DQNConfig())(None, seed=0, init_policy=policy)
    warm = learner_module.TrainerLearner(DQNConfig(), warm_start=True)(
        None, seed=0, init_policy=policy)
    assert seen == [None, policy]
    assert (cold.warm_started, warm.warm_started) == (False, True)


def test_warm_start_recipe_smoke(tmp_path, monkeypatch):
    """Leave-one-out on the committed CartPole library: each source is learned cold and warm
    with the same seed; a rerun goes on from the stored trial, other settings are refused."""
    recipe = load_recipe("warm_start")
    out = tmp_path / "warm"
    argv = ["--domain", "cartpole", "--library", str(ROOT / "zoo" / "cartpole"),
            "--out", str(out), "--smoke", "--trials", "1", "--beat-episodes", "2"]
    result = recipe.main(argv)
    runs = result["runs"]
    assert [(r["task"], r["start"]) for r in runs] == [
        ("cartpole-0", "cold"), ("cartpole-0", "warm"), ("cartpole-1", "cold"),
        ("cartpole-1", "warm")]
    assert [r["warm_started"] for r in runs] == [False, True, False, True]
    assert runs[0]["seed"] == runs[1]["seed"] != runs[2]["seed"]
    assert [b["policy"] for b in result["bars"]] == [1, 0]  # the other source, never its own
    assert result["summary"]["pairs"] == 2
    assert json.loads((out / "results.json").read_text())["runs"] == runs

    def no_training(*args, **kwargs):
        raise AssertionError("a stored trial was trained again")

    monkeypatch.setattr(recipe, "warm_start_trial", no_training)
    assert recipe.main(argv)["runs"] == runs
    with pytest.raises(ValueError, match="other settings"):
        recipe.main([*argv[:-1], "3"])
