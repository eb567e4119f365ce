"""
Policy reuse on synthetic tasks
===============================

**What you will learn**: how the pieces of torchrl-bpr compose: a library of source tasks with
their policies and transition models, the :class:`~torchrl_bpr.BeliefTransform` that turns each
observed transition into a Bayes update of the belief over source tasks, and the
:class:`~torchrl_bpr.BPRActorSelector` that acts with the policy of the most probable task, all
inside a standard torchrl :class:`~torchrl.collectors.Collector`.

**Prerequisites**: torchrl envs and tensordicts. Runs in a few seconds on a CPU; the test suite
executes this file (``tests/test_docs.py``).

The tasks have known linear-Gaussian dynamics ``s' = s + A_j a + noise``, so we know which source
task the belief should find.
"""

import tempfile

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

import torchrl_bpr as bpr
from torchrl_bpr.testing.synthetic import LinearGaussianEnv, linear_gaussian_transitions

torch.manual_seed(0)

######################################################################
# Source tasks
# ------------
# Four source tasks differ in their dynamics matrix. Each has a "policy" (here: a fixed linear
# controller, standing in for a trained TD3 actor) and N = 200 transition samples, from which the
# library fits one Gaussian process per task and output dimension (RBF kernel, the paper's
# outputscale 1, lengthscale 2, noise 0.1).

matrices = [torch.eye(2), -torch.eye(2), torch.tensor([[0.0, 1.0], [-1.0, 0.0]]),
            torch.tensor([[0.0, -1.0], [1.0, 0.0]])]


def controller(A):
    """Drive the state towards 0 under dynamics A: a = -A^T s, clipped to the action box."""
    return TensorDictModule(lambda s: (-s @ A).clamp(-1, 1), in_keys=["observation"],
                            out_keys=["action"])


signal = bpr.TransitionSignal(observation_dim=2, action_dim=2, targets=("next_observation",))
library = bpr.PolicyLibrary(signal, likelihood="gp", likelihood_config={"noise": 0.1})
for j, A in enumerate(matrices):
    # The policy config is how a library rebuilds a trained policy from its weights; these
    # hand-made controllers are not saved, so the config is only a record here.
    library.expand(f"task{j}", {"A": A.tolist()}, controller(A), {"kind": "hand-made"},
                   linear_gaussian_transitions(A, 200, seed=j))
print(library)

######################################################################
# The observation model
# ---------------------
# ``library.likelihood()`` is one module over all tasks: it scores a batch of transitions under
# every source task's model in one call, ``[*B, n]`` log-likelihoods.

likelihood = library.likelihood()
probe = linear_gaussian_transitions(matrices[2], 5, seed=123)
print(likelihood.log_likelihood(probe).argmax(-1))  # task 2 generated these

######################################################################
# Reuse in a target task
# ----------------------
# The target task is close to source task 2. The belief is a transform of the env; the selector
# is the policy. Nothing else in the loop knows about beliefs.

target = LinearGaussianEnv(torch.tensor([[0.1, 0.9], [-1.1, 0.0]]), noise_std=0.1, max_steps=20)
env = TransformedEnv(target, bpr.BeliefTransform(likelihood))
actor = bpr.BPRActorSelector(library)
collector = Collector(env, actor, frames_per_batch=40, total_frames=40,
                      auto_register_policy_transforms=False)
batch = next(iter(collector))
collector.shutdown()

belief = batch["next", "belief"]
print("belief after 1, 2, 3 steps:\n", belief[:3])
print("policy used per step:", batch["policy_index"][:10].tolist())
assert belief[2].argmax() == 2 and belief[19, 2] > 0.99

######################################################################
# Plug-and-play expansion
# -----------------------
# A new task is added without touching the others: its model is fitted on its own samples
# only, and the existing tasks' log-likelihoods stay the same bit for bit.

before = likelihood.log_likelihood(probe)
A_new = torch.tensor([[2.0, 0.0], [0.0, 0.5]])
library.expand("task4", {"A": A_new.tolist()}, controller(A_new), {"kind": "hand-made"},
               linear_gaussian_transitions(A_new, 200, seed=4))
after = library.likelihood().log_likelihood(probe)
assert torch.equal(after[:, :4], before)
print("tasks:", library.names)

######################################################################
# Saving
# ------
# ``save`` writes atomically and ``load`` checks every file. Policies are stored as config plus
# weights, so a library of trained policies (``make_policy`` configs) round-trips; here we save
# the models only, with trained-policy placeholders.

cfg = {"kind": "deterministic", "observation_dim": 2, "action_dim": 2, "low": [-1.0, -1.0],
       "high": [1.0, 1.0], "num_cells": [16]}
saved = bpr.PolicyLibrary(signal, likelihood="gp")
for task in library.tasks:
    saved.expand(task.name, task.params, bpr.make_policy(cfg), cfg, model=task.model)
with tempfile.TemporaryDirectory() as tmp:
    saved.save(f"{tmp}/lib")
    loaded = bpr.PolicyLibrary.load(f"{tmp}/lib")
    assert torch.equal(loaded.likelihood().log_likelihood(probe), after)
print("saved and reloaded:", loaded.names)

######################################################################
# Conclusion
# ----------
# The method is three composable pieces: a likelihood module (GP or MLP) over the source tasks,
# a belief transform, and a selector. Further reading: ``docs/concepts.md`` for the keys and
# formulas, the recipes in ``recipes/`` for the paper's experiments.
