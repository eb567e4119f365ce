"""
Reuse in a collector, with parallel envs and a logger
=====================================================

**What you will learn**: how to run the committed 2-D Navigation library (``zoo/nav2d``) on
target tasks with the plain torchrl machinery: a :class:`~torchrl.collectors.Collector`, a
:class:`~torchrl.envs.ParallelEnv` whose workers are different target tasks, each with its own
:class:`~torchrl_bpr.BeliefTransform`, a torchrl logger
(:class:`~torchrl.record.loggers.CSVLogger`) that records the belief's entropy and the chosen
policy per step, read back afterwards to see when the belief settles, and a
:class:`~torchrl.collectors.MultiSyncCollector` with one collector process per target, shut
down so that the script exits.

**Prerequisites**: the synthetic tutorial (``synthetic_reuse.py``). Runs in a few seconds on a
CPU; the test suite executes this file (``tests/test_docs.py``).
"""

import csv
import functools
import tempfile
from pathlib import Path

import torch
import torch.multiprocessing as mp
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, TransformedEnv
from torchrl.record.loggers import CSVLogger
from torchrl.weight_update import SharedMemWeightSyncScheme

import torchrl_bpr as bpr

ROOT = Path(__file__).resolve().parents[2] if "__file__" in globals() else Path.cwd()
torch.manual_seed(0)

######################################################################
# The source library
# ------------------
# ``zoo/nav2d`` holds four source tasks of 2-D Navigation, one per goal, each with its TD3
# policy and the Gaussian process of its reward (the tasks differ only in the goal, so only
# the reward tells them apart). Loading checks every file against the manifest's checksums.

library = bpr.PolicyLibrary.load(ROOT / "zoo" / "nav2d")
for task in library.tasks:
    print(task.name, task.params)

######################################################################
# One target, in a collector
# --------------------------
# This is the README's snippet. The belief is a transform of the env, the selector is the
# policy: the collector knows about neither. ``auto_register_policy_transforms=False`` tells
# torchrl 0.15's collector that the policy needs no transform of its own added to the env (it
# warns when it is not told). The target's goal (10.5, 10) is near source task 0's (10, 10).

env = TransformedEnv(bpr.envs.make("nav2d", goal=(10.5, 10.0), seed=0),
                     bpr.BeliefTransform(library.likelihood()))
actor = bpr.BPRActorSelector(library)  # reads "belief", writes "policy_index" and "action"
collector = Collector(env, actor, frames_per_batch=50, total_frames=50,
                      auto_register_policy_transforms=False)
batch = next(iter(collector))
collector.shutdown()
# Each episode reaches the goal in about 13 steps; the belief starts uniform in every one, is
# unsure after the first reward and sure after the second.
print("policy per step:", batch["policy_index"].tolist())
print("episodes end after steps:", batch["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist())
assert (batch["policy_index"] == 0).float().mean() > 0.9

######################################################################
# Two targets, one worker each
# ----------------------------
# Each worker of a :class:`~torchrl.envs.ParallelEnv` builds its own env from the function it
# is given, so the belief transform goes *inside* that function: every worker then keeps the
# belief of its own target task, and the batched env returns them stacked, ``[2, n]``. (One
# transform outside the batched env would work as well, ``TransformedEnv(ParallelEnv(...),
# BeliefTransform(...))``, scoring both workers' transitions in one call in the main process;
# ``tests/test_belief.py`` checks that the two agree.) Each worker gets its own copy of the
# likelihood module, which holds no state between steps, only the fitted models.
#
# ``mp_start_method="fork"``: torchrl starts its workers with ``spawn`` by default, which
# imports the main script again in every worker; a script without an
# ``if __name__ == "__main__":`` guard (sphinx-gallery scripts have none) then builds its
# collectors again inside the workers, and this one hangs that way. ``fork`` copies the running
# process instead, with the library already loaded (fine on a CPU; with CUDA, or on platforms
# without fork, keep spawn and put the collection under the guard). A
# :class:`~torchrl.envs.SerialEnv` takes the same arguments and steps the envs in this process:
# the same numbers, without workers.
#
# The second target's goal (-7, -7.5) is near source task 2's (-7, -7).


def target_env(goal, seed):
    """A target task of 2-D Navigation with its own belief over the library's tasks."""
    return TransformedEnv(bpr.envs.make("nav2d", goal=goal, seed=seed),
                          bpr.BeliefTransform(library.likelihood()))


goals = [(10.5, 10.0), (-7.0, -7.5)]
envs = ParallelEnv(2, [functools.partial(target_env, goal, seed) for seed, goal in
                         enumerate(goals)], mp_start_method="fork")

######################################################################
# Logging the belief per step
# ---------------------------
# The collector's batches are ``[2, T]``: one row per worker. After each batch we log, per
# worker and step, the belief's entropy (in nats: log 4 = 1.39 is the uniform prior over the
# four tasks, 0 a belief sure of one task) and the index of the policy that acted. The
# ``"belief"`` of step t is the one the selector read before acting, so the two go together.
# Any torchrl logger takes the same ``log_scalar`` calls (``WandbLogger``,
# ``TensorboardLogger``, ...); ``CSVLogger`` writes one ``step,value`` file per name.

log_dir = Path(tempfile.mkdtemp(prefix="bpr-collector-"))
logger = CSVLogger(exp_name="reuse", log_dir=str(log_dir))
collector = Collector(envs, actor, frames_per_batch=100, total_frames=200,
                      auto_register_policy_transforms=False)
offset = 0
for batch in collector:
    entropy = torch.special.entr(batch["belief"]).sum(-1)  # -sum_j b_j log b_j, [2, T]
    for i in range(len(goals)):
        for t in range(batch.shape[1]):
            logger.log_scalar(f"entropy_env{i}", entropy[i, t].item(), step=offset + t)
            logger.log_scalar(f"policy_env{i}", batch["policy_index"][i, t].item(),
                              step=offset + t)
            logger.log_scalar(f"done_env{i}", batch["next", "done"][i, t].item(),
                              step=offset + t)
    offset += batch.shape[1]
collector.shutdown()  # closes the env too
# Closing a torchrl batched env also sets torch's intra-op thread count (to give back what a
# ParallelEnv took from the main process), so a script that fixed it with
# ``torch.set_num_threads`` sets it again here if what follows depends on it.

######################################################################
# Reading the log back
# --------------------
# The CSV files are in ``<log_dir>/<exp_name>/scalars/<name>.csv``. The belief starts uniform
# at every episode's start (``BeliefTransform(carry_over=True)`` would keep it across episodes,
# as the paper's Algorithm 1 does for the K episodes of one target), so we look at each episode
# on its own: the step from which, until the episode ends, the entropy stays below 0.01 nats
# and the policy is that of the right source task.


def read_scalar(name):
    with open(log_dir / "reuse" / "scalars" / f"{name}.csv") as f:
        return [float(value) for _, value in csv.reader(f)]


def settling_steps(entropy, policy, done, right):
    """Per episode: the first step from which the belief stays settled on task ``right``."""
    steps, start = [], 0
    for end in [t for t, d in enumerate(done) if d]:
        settled = [h < 0.01 and p == right for h, p in
                   zip(entropy[start:end + 1], policy[start:end + 1])]
        steps.append(next(t for t in range(len(settled)) if all(settled[t:])))
        start = end + 1
    return steps


for i, (goal, right) in enumerate(zip(goals, [0, 2])):
    entropy, policy = read_scalar(f"entropy_env{i}"), read_scalar(f"policy_env{i}")
    print(f"target {goal}: entropy of the first steps",
          [round(h, 3) for h in entropy[:5]], "policies", [int(p) for p in policy[:5]])
    steps = settling_steps(entropy, policy, read_scalar(f"done_env{i}"), right)
    print(f"  settled on source task {right} ({library.names[right]}) after {steps} steps "
          "in its episodes")
    assert steps and max(steps) <= 5

######################################################################
# One collector process per target: MultiSyncCollector
# ----------------------------------------------------
# A :class:`~torchrl.collectors.MultiSyncCollector` runs a collector in each of its worker
# processes, each with its own env (here a target task with its own belief, as above) and its
# own copy of the selector, and hands back their batches together, ``[2, T]``, one row per
# worker. It takes no start method: it starts its workers with torch.multiprocessing's
# (``spawn`` unless one is set), so, for the reason given for the ``ParallelEnv`` above, we set
# ``fork`` for it and put the previous one back afterwards. The selector's weights never change
# here; ``SharedMemWeightSyncScheme(atomic=True)``, the default from torchrl 0.16 on, gives each
# worker a copy of its own (torchrl 0.15 warns unless told which).
#
# End it with ``collector.shutdown()`` and then ``del collector``. torchrl 0.15's collector
# otherwise leaves its weight-synchronisation objects to the interpreter's exit, where their
# ``__del__`` waits on a queue: the script prints everything and then hangs (with any policy, a
# plain ``nn.Linear`` on Pendulum too). ``tests/test_docs.py`` runs this file as a script and
# checks that it exits.

previous_start_method = mp.get_start_method(allow_none=True)
mp.set_start_method("fork", force=True)
collector = MultiSyncCollector(
    [functools.partial(target_env, goal, seed) for seed, goal in enumerate(goals)], actor,
    frames_per_batch=40, total_frames=80, auto_register_policy_transforms=False,
    weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
chosen = torch.cat([batch["policy_index"] for batch in collector], -1)  # [2, 40]
collector.shutdown()
del collector
mp.set_start_method(previous_start_method, force=True)
for goal, right, row in zip(goals, [0, 2], chosen):
    print(f"target {goal}: policy {right} acted in {(row == right).float().mean():.0%} of the "
          "steps")
    assert (row == right).float().mean() > 0.8
