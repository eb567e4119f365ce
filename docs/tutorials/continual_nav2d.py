"""
Continual learning on 2-D Navigation
====================================

**What you will learn**: how :class:`~torchrl_bpr.continual.ContinualAgent` reuses the committed
2-D Navigation library (``zoo/nav2d``) on a target it does not know, how its novelty test
notices that, what the learning phase does (train a new policy, collect transitions, fit the new
task's model, expand the library), and why a new policy that does worse than reuse is discarded
by default (``admit_worse``).

**Prerequisites**: the collector tutorial (``reuse_in_a_collector.py``). Runs in a few seconds on
a CPU with the tiny budgets of ``recipes/continual.py --smoke`` (the new policies learn next to
nothing); the test suite executes this file (``tests/test_docs.py``). The full loop is described
in :mod:`torchrl_bpr.continual`.
"""

import copy
import shutil
import tempfile
from pathlib import Path

import torch

import torchrl_bpr as bpr
from torchrl_bpr.continual import ContinualAgent, ContinualConfig
from torchrl_bpr.presets import get_family
from torchrl_bpr.sources import source_learner, training_settings

ROOT = Path(__file__).resolve().parents[2] if "__file__" in globals() else Path.cwd()
torch.manual_seed(0)
torch.set_num_threads(1)  # the envs are tiny; one thread is also what makes timings stable

######################################################################
# A copy of the library
# ---------------------
# The agent expands its library **in place** (and, given ``library_dir``, saves it after every
# expansion), so it works on a copy of ``zoo/nav2d`` in a temporary folder, never on the
# committed one. The four source tasks are four goals; their models are Gaussian processes of
# the reward.

workdir = Path(tempfile.mkdtemp(prefix="bpr-continual-"))
shutil.copytree(ROOT / "zoo" / "nav2d", workdir / "nav2d")
library = bpr.PolicyLibrary.load(workdir / "nav2d")
for task in library.tasks:
    print(task.name, task.params)

######################################################################
# The learner of new policies, with ``--smoke``'s budget
# ------------------------------------------------------
# :func:`~torchrl_bpr.sources.source_learner` turns the family's source training (TD3 for
# nav2d) into a :class:`~torchrl_bpr.continual.TrainerLearner`: the callable the agent asks for
# a new policy. These are the numbers ``recipes/continual.py --smoke`` uses (``Args.SMOKE``):
# 600 frames, one hidden layer of 16 units, 60 transitions for the new task's model.
# ``max_frames=600``: no training on until solved (the smoke run does the same).

SMOKE = dict(frames=600, num_cells=[16], samples=60, model_samples=60, eval_episodes=1,
             init_random_frames=200, batch_size=32, trainer_eval_episodes=1)
training = training_settings("nav2d", **SMOKE, max_frames=SMOKE["frames"])
learner = source_learner("nav2d", training)
print(f"new policies: {learner.algo}, {learner.config.total_frames} frames, "
      f"hidden layers {learner.config.num_cells}")

######################################################################
# The agent and its novelty test
# ------------------------------
# :class:`~torchrl_bpr.continual.ContinualConfig` holds Algorithm 1's settings: K = 4 reuse
# episodes on the target (``episodes``), N transitions of a new task (``samples``), the window
# k = 2 of the novelty test. The test is ``novelty="performance"`` (the default): each source
# policy's return in its own task, measured once from the sources alone (``novelty_episodes``
# episodes each), gives a bound per source; after the first (``burn_in``) episode of a reuse
# phase, a learning phase starts when the mean return of the last k episodes falls below the
# mean bound of the sources the belief settled on in them. No target return enters the bounds.

config = ContinualConfig(episodes=4, samples=training.samples,
                         model_samples=training.model_samples,
                         exploration_sigma=training.exploration, seed=0)
agent = ContinualAgent("nav2d", library, learner, config=config, progress=print)
print("bound per source:", [round(b, 1) for b in agent.detector.bounds.tolist()])

######################################################################
# One far target
# --------------
# The family's far targets are goals none of the sources is close to. The first one is played
# for K = 4 reuse episodes; ``progress=print`` above prints the agent's events as they happen.

target = get_family("nav2d").far_targets[0]
print("target:", target)
models_before = copy.deepcopy([task.model for task in library.tasks])
run = agent.run_target(target)

######################################################################
# What happened. The novelty test fired after episode ``detected_after``: the window mean was
# far below the bound (every source policy heads for its own goal, the wrong place). A learning
# phase ran: first each library policy played a few episodes on the target, and the best
# one's mean return became the bar a new policy must beat. A TD3 policy was then trained on
# the target for 600 frames and evaluated. With this tiny budget it does not beat the bar, so
# the agent **discarded** it (``rejected``) and went on reusing the library as it was: the
# library did not grow.

summary = run.summary()
print("returns:", [round(r, 1) for r in summary["returns"]])
print("reuse phase of each episode:", summary["segments"])
print("novelty test fired after episode", run.detected_after)
phase = run.learning[0]
print(f"learning phase: {phase['frames']} frames, new policy's eval return "
      f"{phase['eval_return']:.1f} vs the library's best {phase['bar']:.1f}; "
      f"rejected: {phase.get('rejected', False)}")
print("library size before/after:", run.library_size_before, run.library_size_after)
assert run.detected_after is not None and run.rejected == 1
assert run.library_size_after == run.library_size_before

######################################################################
# Why discard it? Algorithm 1 expands the library unconditionally: it assumes the learning
# phase finds a good policy. A training run that failed would otherwise enter the library with
# the transition model that explains this target best, and be picked on this target and its
# neighbours ever after: negative transfer. ``admit_worse=False`` (the default) keeps such a
# policy out; ``admit_worse=True`` is the paper's unconditional expansion.
#
# Admitting the new policy
# ------------------------
# To see the expansion with the same tiny budget, a second agent on a fresh copy of the library
# admits the new policy whatever it scores.

shutil.rmtree(workdir / "nav2d")
shutil.copytree(ROOT / "zoo" / "nav2d", workdir / "nav2d")
library = bpr.PolicyLibrary.load(workdir / "nav2d")
models_before = copy.deepcopy([task.model for task in library.tasks])
agent = ContinualAgent("nav2d", library, learner,
                       config=ContinualConfig.from_dict({**config.to_dict(), "admit_worse": True}),
                       progress=print)
run = agent.run_target(target)
print("library size before/after:", run.library_size_before, run.library_size_after)
print("new entry:", library.names[run.new_entry], library.tasks[run.new_entry].params)
print("reuse phase of each episode:", run.summary()["segments"])
print("library size seen by each episode:", run.summary()["library_sizes"])
assert run.learned and run.library_size_after == run.library_size_before + 1

######################################################################
# This is the negative transfer that ``admit_worse=False`` guards against: the new entry's model
# explains the target best (it was fitted there), so the belief settles on it at once, and its
# policy, which learned next to nothing in 600 frames, plays the last episode far worse than the
# reused source policies did.

print(f"last episode: {run.episodes[-1].ret:.1f} (reuse before learning: "
      f"{run.episodes[0].ret:.1f}); belief settled on task {run.correct_source} after "
      f"{run.identification_steps:.0f} step(s)")

######################################################################
# The new task's model: fitted on transitions of all the library's policies
# --------------------------------------------------------------------------
# The N transitions of the new task are collected on the target under *every* library policy
# plus the new one, with exploration noise
# (:func:`~torchrl_bpr.trainers.collect_mixed_transitions`), and the new task's model is fitted
# on them (:meth:`~torchrl_bpr.PolicyLibrary.fit_model`). The reason: during reuse the belief
# scores every transition under every task's model while whichever policy it prefers is acting.
# A model fitted only on its own policy's states and actions has never seen the regions the
# other policies visit; there it predicts its prior, and a wrong task's model can then explain
# a transition better than the right one's. Mixed samples make every model an answer for the
# states and actions any library policy produces.

new = library.tasks[run.new_entry]
print("transitions of the new task:", new.transitions.shape[0],
      "| fitted on:", new.info["model_samples"])

######################################################################
# The other tasks' models are untouched
# -------------------------------------
# Expansion is plug-and-play: :meth:`~torchrl_bpr.PolicyLibrary.expand` appends one task and
# changes nothing about the existing entries, bit for bit. No model is refitted, and the
# belief simply gains one more entry (the next reuse phase starts from the uniform prior over
# five tasks).


def same(a, b):
    """Whether two models (dicts of tensors and plain values) are equal, bit for bit."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


unchanged = [same(before, task.model) for before, task in zip(models_before, library.tasks)]
print("old tasks' models unchanged:", unchanged)
assert all(unchanged)
shutil.rmtree(workdir)

######################################################################
# Next steps
# ----------
# ``recipes/continual.py --domain nav2d --targets far`` runs the whole protocol: every far
# target in turn with one growing library, several trials, the fixed library (BPR and our
# method without learning) and learning from scratch for comparison, with the family's real
# training budget; ``--admit-worse`` is the switch used above.
