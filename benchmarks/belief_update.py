"""Time one belief update (log-likelihood of a transition under all n source models + Bayes step)
for torchrl-bpr's likelihood modules and the alternatives a user would otherwise pick, in one run.

    python benchmarks/belief_update.py --out benchmarks/results/belief_update.json

GP rows (exact GP per task and output dimension, RBF, paper hyperparameters):
- ``ours``: GPTransitionLikelihood (cached Cholesky factor per task, float64, exact at any N);
- ``gpytorch_loop``: a Python loop over n GPyTorch ExactGP models (one per task, batched over
  the output dimensions), GPyTorch's default settings;
- ``gpytorch_batched`` / ``gpytorch_batched_fast_pred_var``: one GPyTorch model batched over
  (task, output), without and with ``fast_pred_var`` (LOVE).
MLP rows: ``ours`` (stacked weights, one baddbmm per layer) against ``mlp_loop`` (a Python loop
over n torchrl MLPs); Gaussian noise, or Student's t with ``--mlp-df`` (both sides).

Every row reports the median wall time per update (after warm-up) and the largest absolute
log-likelihood error against a float64 closed-form reference, so that speed never hides an error.
Ratios are against ``ours`` timed in the same process. Peers too slow or too large for this
machine are skipped with the reason recorded.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import gpytorch
import torch
from torch import nn
from torchrl.modules import MLP

from torchrl_bpr.experiments.benchmark_record import benchmark_record, write_benchmark
from torchrl_bpr.likelihoods import (
    GPTransitionLikelihood,
    MLPTransitionLikelihood,
    TransitionSignal,
)

# (observation, action, y) dims of the project's envs: Nav2D (s,a,r), LunarLander (s,a,s'),
# Ant (s,a,r,s'); Humanoid with y = s' (the heavier signal).
GP_DIMS = {"nav2d": (2, 2, 1), "lunarlander": (8, 2, 8), "ant": (109, 8, 110),
           "lunarlander_env": (8, 2, 8)}
# "lunarlander_env": transitions of the real LunarLander tasks (random actions, one engine power
# per task) instead of random inputs; the others draw x from a standard normal, which in 10+
# dimensions at lengthscale 2 gives a kernel matrix with a flat spectrum (no low-rank structure).
MLP_DIMS = {"ant": (109, 8, 110), "humanoid": (352, 17, 352), "humanoid_sar": (352, 17, 1)}
# "humanoid_sar": the paper's Humanoid signal (s, a, r), y = r.


def signal_for(obs_dim: int, act_dim: int, y_dim: int) -> TransitionSignal:
    targets = {1: ("reward",), obs_dim: ("next_observation",),
               obs_dim + 1: ("reward", "next_observation")}[y_dim]
    return TransitionSignal(obs_dim, act_dim, targets=targets, delta=False)
FULL = dict(ranks=(64, 128, 256, "auto"), gp_sizes=(200, 1000, 2000), gp_tasks=(4, 16), batches=(1, 64), mlp_tasks=(4, 64),
            mlp_cells=((256, 256),), repeats=30, peer_budget_s=20.0, max_peer_bytes=6e9)
QUICK = dict(ranks=(16, "auto"), gp_sizes=(50,), gp_tasks=(2,), batches=(1, 3), mlp_tasks=(2,),
             mlp_cells=((256, 256),), repeats=2,
             peer_budget_s=5.0, max_peer_bytes=1e8)
GP_DOMAINS_QUICK = ("nav2d", "lunarlander_env")


def median_ms(fn, repeats: int, budget_s: float) -> float:
    fn()  # warm-up (and caches)
    times = []
    start = time.perf_counter()
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
        if time.perf_counter() - start > budget_s:
            break
    return 1e3 * statistics.median(times)


def bayes(log_belief: torch.Tensor, log_lik: torch.Tensor) -> torch.Tensor:
    return torch.log_softmax(log_belief + log_lik, dim=-1)


# -- GP --------------------------------------------------------------------------------------
def gp_tasks(n, N, obs_dim, act_dim, y_dim, seed=0):
    """n tasks of smooth random dynamics y = sin(x W_j) + noise, x in the unit-ish cube."""
    g = torch.Generator().manual_seed(seed)
    tasks = []
    for _ in range(n):
        x = torch.randn(N, obs_dim + act_dim, generator=g, dtype=torch.float64)
        W = torch.randn(obs_dim + act_dim, y_dim, generator=g, dtype=torch.float64) / math.sqrt(
            obs_dim + act_dim)
        y = torch.sin(x @ W) + 0.1 * torch.randn(N, y_dim, generator=g, dtype=torch.float64)
        tasks.append((x, y, W))
    return tasks


def lunarlander_tasks(n, N, seed=0):
    """n LunarLander tasks (engine powers on a grid) of N random-action transitions each, and a
    held-out target task's transitions: x = (s, a), y = s' - s, as the project's signal."""
    import torchrl_bpr.envs as envs

    powers = [((i % 4) / 3 - 0.5, (i // 4 % 4) / 3 - 0.5) for i in range(n)]

    def rollouts(power, count, env_seed):
        env = envs.make("lunarlander", power=power)
        env.set_seed(env_seed)
        torch.manual_seed(env_seed)
        tds, k = [], 0
        while k < count:
            td = env.rollout(1000, break_when_any_done=True)
            tds.append(td)
            k += td.shape[0]
        td = torch.cat(tds)[:count]
        x = torch.cat([td["observation"], td["action"]], -1).double()
        return x, (td["next", "observation"] - td["observation"]).double()

    tasks = [(*rollouts(p, N, seed + j), None) for j, p in enumerate(powers)]
    return tasks, rollouts((0.25, 0.1), 64, seed + 999)


def gp_reference(tasks, x_test, y_test, noise=0.1, lengthscale=2.0):
    """log N(y; mu, var + noise) by torch.linalg.solve on the full kernel matrix (float64)."""
    out = []
    for x, y, _ in tasks:
        def k(a, b):
            return torch.exp(-torch.cdist(a, b).square() / (2 * lengthscale**2))
        K = k(x, x) + noise * torch.eye(len(x), dtype=torch.float64)
        ks = k(x_test, x)
        mean = ks @ torch.linalg.solve(K, y)
        var = 1.0 - (ks * torch.linalg.solve(K, ks.T).T).sum(-1) + noise
        ll = -0.5 * (math.log(2 * math.pi) + var.log()[:, None] + (y_test - mean).square()
                     / var[:, None]).sum(-1)
        out.append(ll)
    return torch.stack(out, -1)


class _ExactGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, batch):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(batch_shape=batch), batch_shape=batch)

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def gpytorch_model(xs, ys):
    """A GPyTorch model batched over the leading dims of ``ys`` [..., N] (paper hyperparameters)."""
    batch = ys.shape[:-1]
    likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch).double()
    model = _ExactGP(xs, ys, likelihood, batch).double()
    model.covar_module.outputscale = torch.ones(batch, dtype=torch.float64)
    model.covar_module.base_kernel.lengthscale = torch.full((*batch, 1, 1), 2.0, dtype=torch.float64)
    likelihood.noise = torch.full((*batch, 1), 0.1, dtype=torch.float64)
    return model.eval(), likelihood.eval()


def gpytorch_log_lik(model, likelihood, x_test, y_test):
    """[B, *batch] log-likelihoods summed over outputs, from likelihood(model(x))."""
    with torch.no_grad():
        pred = likelihood(model(x_test))
        mean, var = pred.mean, pred.variance  # [*batch, B]
        ll = -0.5 * (math.log(2 * math.pi) + var.log() + (y_test - mean).square() / var)
    return ll


def bench_gp(cfg, domains, out):
    for name in domains:
        obs_dim, act_dim, y_dim = GP_DIMS[name]
        for N in cfg["gp_sizes"]:
            for n in cfg["gp_tasks"]:
                if name == "lunarlander_env":
                    tasks, (x_target, y_target) = lunarlander_tasks(n, N)
                else:
                    tasks = gp_tasks(n, N, obs_dim, act_dim, y_dim)
                dx = obs_dim + act_dim
                states = [{"train_x": x, "train_y": y, "outputscale": torch.ones(1, dtype=torch.float64),
                           "lengthscale": torch.tensor([2.0], dtype=torch.float64),
                           "noise": torch.tensor([0.1], dtype=torch.float64)}
                          for x, y, _ in tasks]
                ours = GPTransitionLikelihood(signal_for(obs_dim, act_dim, y_dim), states)
                # The fast mode, certified (recomputes what its bound cannot keep within
                # 0.01 nat) and not (for the share of transitions that needed recomputing).
                fast_modes = {r: (GPTransitionLikelihood(ours.signal, states, variance_rank=r),
                                  GPTransitionLikelihood(ours.signal, states, variance_rank=r,
                                                         variance_tolerance=None))
                              for r in cfg["ranks"] if r == "auto" or r < N}
                for B in cfg["batches"]:
                    g = torch.Generator().manual_seed(1)
                    if name == "lunarlander_env":
                        x_test, y_test = x_target[:B], y_target[:B]
                    else:
                        x_test = torch.randn(B, dx, generator=g, dtype=torch.float64)
                        y_test = torch.sin(x_test @ tasks[0][2]) + 0.1 * torch.randn(
                            B, y_dim, generator=g, dtype=torch.float64)
                    ref = gp_reference(tasks, x_test, y_test)
                    log_belief = torch.full((B, n), -math.log(n), dtype=torch.float64)
                    row = dict(model="gp", domain=name, x_dim=dx, y_dim=y_dim, N=N, n=n, B=B)
                    rows = []

                    def ours_update():
                        return bayes(log_belief, ours._log_likelihood_xy(x_test, y_test))
                    t_ours = median_ms(ours_update, cfg["repeats"], cfg["peer_budget_s"])
                    err = (ours._log_likelihood_xy(x_test, y_test) - ref).abs().max().item()
                    rows.append(dict(row, method="ours", median_ms=t_ours, max_abs_ll_error=err))
                    for rank, (fast, loose) in fast_modes.items():  # the low-rank variance mode
                        t_fast = median_ms(lambda f=fast: bayes(log_belief, f._log_likelihood_xy(x_test, y_test)),
                                           cfg["repeats"], cfg["peer_budget_s"])
                        ll, bound = fast.log_likelihood_and_error_bound_xy(x_test, y_test)
                        loose_bound = loose.log_likelihood_and_error_bound_xy(x_test, y_test)[1]
                        rows.append(dict(
                            row, method=f"ours_rank_{rank}", median_ms=t_fast,
                            max_abs_ll_error=(ll - ref).abs().max().item(),
                            max_error_bound=bound.max().item(),
                            recomputed_fraction=(loose_bound > fast.config().variance_tolerance)
                            .double().mean().item(),
                            ranks=[gr["key"][2] for gr in fast._groups],
                        ))

                    peer_bytes = 8 * n * y_dim * N * N * 3
                    if peer_bytes > cfg["max_peer_bytes"]:
                        for m in ("gpytorch_loop", "gpytorch_batched", "gpytorch_batched_fast_pred_var"):
                            rows.append(dict(row, method=m, skipped=f"needs ~{peer_bytes / 1e9:.0f} GB"))
                    else:
                        rows += gp_peers(row, tasks, x_test, y_test, ref, log_belief, cfg)
                    for r in rows:
                        if "median_ms" in r:
                            r["ratio_vs_ours"] = r["median_ms"] / t_ours
                        out.append(r)
                        print(_fmt(r), flush=True)


def gp_peers(row, tasks, x_test, y_test, ref, log_belief, cfg):
    n, y_dim = row["n"], row["y_dim"]
    rows = []
    # One GPyTorch model per task (batched over outputs), default settings, in a Python loop.
    models = []
    for x, y, _ in tasks:
        xs = x.expand(y_dim, *x.shape).contiguous()
        models.append(gpytorch_model(xs, y.mT.contiguous()))
    xt = x_test.expand(y_dim, *x_test.shape)

    def loop():
        ll = torch.stack([gpytorch_log_lik(m, lik, xt, y_test.mT).sum(0) for m, lik in models], -1)
        return bayes(log_belief, ll)

    def loop_ll():
        return torch.stack([gpytorch_log_lik(m, lik, xt, y_test.mT).sum(0) for m, lik in models], -1)

    rows.append(_peer(row, "gpytorch_loop", loop, loop_ll, ref, cfg))
    # One model batched over (task, output).
    X = torch.stack([x for x, _, _ in tasks]).unsqueeze(1).expand(n, y_dim, *tasks[0][0].shape)
    Y = torch.stack([y.mT for _, y, _ in tasks])
    batched, blik = gpytorch_model(X.contiguous(), Y.contiguous())
    xb = x_test.expand(n, y_dim, *x_test.shape)

    def batched_ll():
        return gpytorch_log_lik(batched, blik, xb, y_test.mT).sum(1).mT

    rows.append(_peer(row, "gpytorch_batched", lambda: bayes(log_belief, batched_ll()), batched_ll,
                      ref, cfg))
    fast = lambda: bayes(log_belief, batched_ll())  # noqa: E731

    with gpytorch.settings.fast_pred_var():
        batched.prediction_strategy = None  # build the LOVE cache under the setting
        rows.append(_peer(row, "gpytorch_batched_fast_pred_var", fast, batched_ll, ref, cfg))
    return rows


def _peer(row, method, update, log_lik, ref, cfg):
    try:
        t = median_ms(update, cfg["repeats"], cfg["peer_budget_s"])
        err = (log_lik() - ref).abs().max().item()
    except RuntimeError as e:  # out of memory and the like
        return dict(row, method=method, skipped=str(e)[:200])
    return dict(row, method=method, median_ms=t, max_abs_ll_error=err)


def env_step_ms(cfg) -> dict:
    """Cost of one step of LunarLander, Ant and Humanoid (source 0 of each domain), as a torchrl
    env (as the reuse loop steps it) and in raw gymnasium, random actions."""

    import torchrl_bpr.envs as envs

    out = {}
    for domain in ("lunarlander", "ant", "humanoid"):
        params = envs.get_domain(domain).sources[0]
        env = envs.make(domain, **params)
        env.set_seed(0)
        state = {"td": env.reset()}

        def torchrl_step(env=env, state=state):
            td = env.step(env.rand_action(state["td"]))
            state["td"] = env.reset() if td["next", "done"].any() else env.step_mdp(td)

        raw = envs.make_gym(domain, **params)
        raw.reset(seed=0)
        raw.action_space.seed(0)

        def gym_step(raw=raw):
            *_, terminated, truncated, _ = raw.step(raw.action_space.sample())
            if terminated or truncated:
                raw.reset()

        reps = cfg["repeats"] * 30
        out[f"{domain}_torchrl_env_step_ms"] = median_ms(torchrl_step, reps, cfg["peer_budget_s"])
        out[f"{domain}_gymnasium_step_ms"] = median_ms(gym_step, reps, cfg["peer_budget_s"])
        env.close()
        raw.close()
    return out


# -- MLP -------------------------------------------------------------------------------------
def bench_mlp(cfg, out, df=None):
    for cells in cfg["mlp_cells"]:
        for name, (obs_dim, act_dim, y_dim) in MLP_DIMS.items():
            _bench_mlp_dims(cfg, out, tuple(cells), name, obs_dim, act_dim, y_dim, df)


def _bench_mlp_dims(cfg, out, cells, name, obs_dim, act_dim, y_dim, df=None):
    signal = signal_for(obs_dim, act_dim, y_dim)
    dx = obs_dim + act_dim
    for n in cfg["mlp_tasks"]:
        torch.manual_seed(0)
        nets = [MLP(in_features=dx, out_features=y_dim, num_cells=list(cells),
                    activation_class=nn.ReLU) for _ in range(n)]
        states = []
        for net in nets:
            lin = [m for m in net.modules() if isinstance(m, nn.Linear)]
            states.append({"weights": [m.weight.detach() for m in lin],
                           "biases": [m.bias.detach() for m in lin],
                           "x_mean": torch.zeros(dx), "x_std": torch.ones(dx),
                           "y_mean": torch.zeros(y_dim), "y_std": torch.ones(y_dim),
                           "variance": torch.full((y_dim,), 0.1)})
        ours = MLPTransitionLikelihood(signal, states, num_cells=cells, df=df)
        for B in cfg["batches"]:
            x = torch.randn(B, dx)
            y = torch.randn(B, y_dim)
            log_belief = torch.full((B, n), -math.log(n), dtype=torch.float64)

            def loop_ll():
                with torch.no_grad():
                    means = torch.stack([net(x) for net in nets])  # [n, B, y]
                if df is not None:
                    noise = torch.distributions.StudentT(df, means.double(), 0.1**0.5)
                    return noise.log_prob(y.double()).sum(-1).mT
                r2 = (y.double() - means.double()).square()
                return (-0.5 * (math.log(2 * math.pi * 0.1) + r2 / 0.1).sum(-1)).mT

            ref = loop_ll()
            row = dict(model="mlp", domain=name, x_dim=dx, y_dim=y_dim, n=n, B=B,
                       num_cells=list(cells), df=df)
            with torch.no_grad():
                t_ours = median_ms(lambda: bayes(log_belief, ours._log_likelihood_xy(x, y)),
                                   cfg["repeats"] * 3, cfg["peer_budget_s"])
                err = (ours._log_likelihood_xy(x, y) - ref).abs().max().item()
                t_loop = median_ms(lambda: bayes(log_belief, loop_ll()), cfg["repeats"] * 3,
                                   cfg["peer_budget_s"])
            for r in (dict(row, method="ours", median_ms=t_ours, max_abs_ll_error=err),
                      dict(row, method="mlp_loop", median_ms=t_loop, max_abs_ll_error=0.0)):
                r["ratio_vs_ours"] = r["median_ms"] / t_ours
                out.append(r)
                print(_fmt(r), flush=True)


def _fmt(r):
    size = f"N={r['N']:>5} " if "N" in r else ""
    time_s = f"{r['median_ms']:10.3f} ms  x{r['ratio_vs_ours']:8.1f}  err {r['max_abs_ll_error']:.1e}" \
        if "median_ms" in r else f"skipped: {r['skipped']}"
    return (f"{r['model']:>3} {r['domain']:>11} {size}n={r['n']:>3} B={r['B']:>3} "
            f"{r['method']:>31}  {time_s}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="tiny configuration (the tests use it)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--skip-gp", action="store_true")
    p.add_argument("--note", default="", help="conditions of the run, shown on docs/performance.md")
    p.add_argument("--gp-domains", nargs="+", choices=sorted(GP_DIMS), default=None,
                   help="GP dims to run (default: all; --quick: nav2d and lunarlander_env)")
    p.add_argument("--skip-mlp", action="store_true")
    p.add_argument("--mlp-widths", type=int, nargs="+", default=None,
                   help="hidden width of the two-layer MLP models, one set of rows each "
                        "(default 256)")
    p.add_argument("--mlp-df", type=float, default=None,
                   help="Student's t noise with these degrees of freedom (default: Gaussian)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = dict(QUICK if args.quick else FULL)
    if args.mlp_widths:
        cfg["mlp_cells"] = tuple((w, w) for w in args.mlp_widths)
    rows: list[dict] = []
    t0 = time.perf_counter()
    env_steps = env_step_ms(cfg)
    print(env_steps, flush=True)
    if not args.skip_gp:
        bench_gp(cfg, args.gp_domains or (GP_DOMAINS_QUICK if args.quick else tuple(GP_DIMS)), rows)
    if not args.skip_mlp:
        bench_mlp(cfg, rows, df=args.mlp_df)
    result = benchmark_record(
        "belief_update", argv, started=t0, quick=args.quick, threads=args.threads,
        gpytorch=gpytorch.__version__, note=args.note, env_step=env_steps, rows=rows)
    write_benchmark(args.out, result)
    return result


if __name__ == "__main__":
    main()
