"""
Your own task family
====================

**What you will learn**: how to describe a task family of your own as one
:class:`~torchrl_bpr.TaskFamily` object, train its source library with the recipe functions,
and reuse it on target tasks, with nothing else in the project changed.

**Prerequisites**: the synthetic tutorial (``synthetic_reuse.py``). Runs in well under a minute
on a CPU at its default (tiny) budget; the test suite executes this file
(``tests/test_docs.py``). The contract of every field is in ``docs/task_families.md``.

The family: gymnasium's ``Pendulum-v1``, whose constructor takes the gravity ``g``. Two source
tasks, a weak gravity (g = 2) and a strong one (g = 20); the targets are close to one of them.
"""

import importlib.util
import json
import os
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] if "__file__" in globals() else Path.cwd()

######################################################################
# The family, in a file of your own
# ---------------------------------
# Everything a recipe needs to know about a domain is in the one object: the gymnasium id, the
# constructor keywords that make a task (``param_names``), the task lists, what the observation
# model predicts (gravity changes the dynamics, so ``next_observation``: (s, a, s')), and how
# the source policies train. The observation and action sizes and the episode limit are read
# from gymnasium when not given; ``max_steps`` here shortens Pendulum's 200 steps for speed.
# The training budget is tiny on purpose: the policies learn little, but identifying the task
# needs only the transition models, not good policies.

FAMILY_FILE = '''
from torchrl_bpr import SourceTraining, TaskFamily

PENDULUM = TaskFamily(
    name="pendulum-gravity",
    env_id="Pendulum-v1",
    param_names=("g",),
    sources=[{"g": 2.0}, {"g": 20.0}],
    near_targets=[{"g": 2.5}, {"g": 3.0}, {"g": 18.0}, {"g": 16.0}],
    signal=("next_observation",),
    max_steps=100,
    training=SourceTraining(frames=600, init_random_frames=200, batch_size=64,
                            num_cells=(32, 32), samples=300, model_samples=200,
                            eval_episodes=2, trainer_eval_episodes=1),
)
'''

workdir = Path(tempfile.mkdtemp(prefix="bpr-family-"))
(workdir / "my_families.py").write_text(FAMILY_FILE)
start_dir = os.getcwd()
os.chdir(workdir)  # "my_families:PENDULUM" is imported from the current directory


def recipe(name):
    """A recipe of the project's ``recipes/`` folder, as a module (its ``main(argv)``)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


######################################################################
# Train the source library
# ------------------------
# ``--domain my_families:PENDULUM`` works in every recipe. ``train_sources`` trains one TD3
# policy per source task, then collects each task's transitions and fits its GP.
#
# Why each task's transitions come from *all* the library's policies
# (:func:`~torchrl_bpr.trainers.collect_mixed_transitions`, as ``recipes/train_sources.py``
# does): during reuse, the belief scores every transition of the target under every task's
# model, while whichever library policy the belief currently prefers is acting. A model fitted
# only on its own policy's state-action pairs has never seen the states and actions the other
# policies produce; there its prediction is the prior, and a wrong task's model can explain a
# transition better than the right one's just because the right one was never asked about
# that region. Fitting every task's model on data from all policies (plus exploration noise)
# covers the (s, a) region the reuse loop actually visits, so the models are compared where
# they know something.

recipe("train_sources").main(["--domain", "my_families:PENDULUM", "--out", "lib", "--threads", "1",
                              "--no-progress"])

import torchrl_bpr as bpr  # noqa: E402

library = bpr.PolicyLibrary.load("lib")
print(library)  # the manifest records "my_families:PENDULUM", so later calls find the family

######################################################################
# Reuse it on the near targets
# ----------------------------
# The reuse recipe runs the method (per-step belief over the source tasks) and the paper's
# baselines on each target. ``--correct-source nearest`` scores identification against the
# source closest in parameters: the policies are barely trained, so the hindsight-best policy
# would say little here.

results = recipe("reuse").main([
    "--domain", "my_families:PENDULUM", "--library", "lib", "--out", "reuse", "--trials", "2",
    "--episodes", "2", "--methods", "ours", "oracle", "--oracle-episodes", "1",
    "--correct-source", "nearest", "--no-plots", "--quiet"])
ours = results["methods"]["ours"]
print(f"correct source rate {ours['correct_source_rate']:.2f}, identification after "
      f"{ours['identification_steps_median']} steps (median)")

######################################################################
# Which source did the belief pick?
# ---------------------------------
# ``beliefs.pt`` holds every run's belief trajectory; the last belief of each target's first
# trial says which source task the target was taken for.

from torchrl_bpr.experiments.results import read_results_file  # noqa: E402

beliefs = read_results_file("reuse", "beliefs.pt")
for i, target in enumerate(results["target_params"]):
    run = i * beliefs["trials"]
    steps = beliefs["episode"][run] >= 0
    picked = int(beliefs["belief"][run][steps][-1].argmax())
    print(f"target g = {target['g']:4.1f}: belief on {library.names[picked]} "
          f"(g = {library.tasks[picked].params['g']})")
    assert library.tasks[picked].params["g"] == (2.0 if target["g"] < 10 else 20.0)

# The same family can also be registered under its name (``bpr.register_domain(PENDULUM)`` in
# a module of yours that runs first), after which ``--domain pendulum-gravity`` works too.
print(json.dumps(bpr.presets.get_family("my_families:PENDULUM").training.to_dict()))
os.chdir(start_dir)
