"""The task belief over source tasks, updated by Bayes' rule after every step (paper Eq. 10).

:class:`BeliefTransform` keeps it on an env; its settings are a :class:`BeliefConfig`
(:mod:`.config`). The checks of the transforms' order (:mod:`.order`), the rule-out warning
(:mod:`.exclusion`) and the offline filter along a stored rollout (:mod:`.offline`) are modules
of their own.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Bounded, Composite, OneHot, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _get_reset

from ..bayes import DEFAULT_EVIDENCE_CAP, bayes_update
from ..likelihoods.base import TransitionLikelihood
from .config import BeliefConfig, belief_config
from .exclusion import EXCLUSION_MARGIN, EXCLUSION_PATIENCE, advance_streak, exclusion_message
from .keys import _as_tuple, _last, _strip_next, _suffix
from .offline import filter_rollout
from .order import TransformOrderWarning, order_conflicts, order_message

__all__ = ["DEFAULT_EVIDENCE_CAP", "EXCLUSION_MARGIN", "EXCLUSION_PATIENCE", "BeliefConfig",
           "BeliefTransform", "TransformOrderWarning", "bayes_update"]

class BeliefTransform(Transform):
    """Keeps the belief over n source tasks for every env of a batch.

    After each step the transform asks the likelihood module for ``log P_j(y | x)`` of the
    observed transition (x = (observation, action), y from (reward, next observation)), adds it
    to ``log belief`` and renormalises in log space::

        belief_t(j) = P_j(y_t | x_t) belief_{t-1}(j) / sum_j' P_j'(y_t | x_t) belief_{t-1}(j')

    On reset the belief of the envs being reset returns to the prior (uniform by default); the
    others keep theirs. The belief is declared as state as well as observation, so that batched
    envs forward it (see torchrl's ``full_state_spec``).

    Args:
        likelihood: a :class:`~torchrl_bpr.likelihoods.TransitionLikelihood` over the n source tasks.

    Keyword Args:
        config: the belief's settings, a :class:`BeliefConfig`: ``prior`` (``[n]``, default
            uniform), ``update_every`` (N0), ``temperature``, ``evidence_cap`` (default
            :data:`~torchrl_bpr.bayes.DEFAULT_EVIDENCE_CAP`; ``None``: the paper's exact
            rule), ``floor`` and ``on_nonfinite`` (``"raise"`` or ``"skip"``). Its fields are
            also accepted as keywords instead (``update_every=3``), which build it; a keyword
            together with ``config=`` is refused (``TypeError``), so that no setting is
            silently overridden. Default: the paper's filter with the evidence cap.
        belief_key: where the belief goes (``[*B, n]``, sums to 1).
        log_likelihood_key: where ``log P_j`` of the last transition goes (``[*B, n]``; zero after
            a reset).
        carry_over: keep each env's belief across episode ends (the paper's Algorithm 1 sets
            the prior once per target task, before its K episodes). A full reset
            (``env.reset()`` without a ``"_reset"`` mask) or :meth:`forget` starts from the prior
            again. The carried belief is kept on the transform: torchrl's auto-resets
            (``maybe_reset``) hide the previous state from ``_reset``. Inside ``ParallelEnv``
            workers each worker carries its own; :meth:`forget` there does not reach them.
        dtype: dtype of the belief (float64 keeps long products exact).

    The action is scored as the env applies it: a continuous action outside the action spec's
    box is projected into it (gymnasium's and MuJoCo's envs clip out-of-range actions), and a
    discrete action must be a valid one-hot or index. With a prior that gives some tasks
    probability 0, a warning is raised (once) when, for :data:`EXCLUSION_PATIENCE` steps in a
    row, tasks with probability 0 explain the transitions better than every task left.

    The order of the transforms: the transform reads the observation at t from the root
    tensordict, after every transform of the env's chain, and the reward and next observation
    from the base env's output after the transforms before it only. A transform that writes one
    of those keys where the belief sees it (an ``ObservationNorm`` on ``"observation"``
    anywhere, a ``RewardScaling`` before the belief) changes what is scored, and a
    :class:`TransformOrderWarning` naming it and the key is raised once when the env's specs
    are built; dtype casts (``DoubleToFloat``) and transforms that write keys of their own
    (``StepCounter``, ``RewardSum``, an ``ObservationNorm`` with ``out_keys`` of its own) do
    not. Put the belief first, write transformed values to keys of their own, or fit the models
    on transitions of the transformed env.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_bpr import BeliefTransform
        >>> from torchrl_bpr.likelihoods import GPTransitionLikelihood, TransitionSignal
        >>> env = GymEnv("Pendulum-v1")
        >>> data = env.rollout(50).reshape(-1)
        >>> sig = TransitionSignal(3, 1, targets=("reward",))
        >>> gp = GPTransitionLikelihood.from_datasets(sig, [data, data])
        >>> env = TransformedEnv(env, BeliefTransform(gp))
        >>> env.rollout(3)["next", "belief"].shape
        torch.Size([3, 2])
    """

    def __init__(
        self,
        likelihood: TransitionLikelihood,
        *,
        config: BeliefConfig | None = None,
        belief_key: NestedKey = "belief",
        log_likelihood_key: NestedKey = "transition_log_likelihood",
        carry_over: bool = False,
        dtype: torch.dtype = torch.float64,
        **settings: Any,
    ):
        if not isinstance(likelihood, TransitionLikelihood):
            raise TypeError(
                f"likelihood must be a TransitionLikelihood, got {type(likelihood).__name__}"
            )
        n = likelihood.num_tasks
        if n < 1:
            raise ValueError("BeliefTransform needs at least one source task")
        config = belief_config(config, settings, owner="BeliefTransform")
        # A prior given as a tensor keeps its device (the config holds its values).
        prior = _prior_tensor(config, n, dtype, getattr(settings.get("prior"), "device", None))
        self._pending_key = _suffix(belief_key, "_pending_log_likelihood")
        self._count_key = _suffix(belief_key, "_steps_since_update")
        out_keys = [belief_key, log_likelihood_key]
        if config.update_every > 1:
            out_keys += [self._pending_key, self._count_key]
        super().__init__(in_keys=list(likelihood.in_keys), out_keys=out_keys)
        self.likelihood = likelihood
        self.config = config
        self.register_buffer("prior", prior / prior.sum())
        self.belief_key = belief_key
        self.log_likelihood_key = log_likelihood_key
        self.update_every = config.update_every
        self.temperature = config.temperature
        self.floor = config.floor
        self.evidence_cap = config.evidence_cap
        self.on_nonfinite = config.on_nonfinite
        self.carry_over = bool(carry_over)
        self.num_tasks = n
        self.register_buffer("_carried", torch.empty(0, dtype=dtype), persistent=False)
        # Bounds of a continuous action box (set with the specs) to score the applied action.
        self.register_buffer("_action_low", torch.empty(0), persistent=False)
        self.register_buffer("_action_high", torch.empty(0), persistent=False)
        self._action_box_unset = True
        # Whether the env takes one-hot actions only (its spec is OneHot): it would apply an
        # index as another action than the one the likelihood scores.
        self._one_hot_env = False
        self._keys: tuple[NestedKey, NestedKey] | None = None  # the parent's reset and done keys
        self._next_key_cache = None  # (likelihood, reward key, next observation key) in a step
        # Consecutive steps in which ruled-out tasks fit better, per env (see the warning).
        # Only a prior with zeros rules tasks out by itself; tracking costs a few ops a step.
        self._track_exclusion = bool((self.prior == 0).any())
        self.register_buffer("_exclusion_streak", torch.empty(0, dtype=torch.int64),
                             persistent=False)
        self._warned_exclusion = False
        self._warned_order: set[tuple[str, NestedKey]] = set()

    def forget(self) -> None:
        """Drop the carried belief (``carry_over=True``): the next reset sets the prior."""
        self._carried = torch.empty(0, dtype=self.prior.dtype, device=self.prior.device)

    def keep_rows(self, keep: torch.Tensor) -> None:
        """Keep only the envs ``keep`` (a bool mask or indices over the batch of the last step)
        in the per-env state the transform holds (the carried belief, the rule-out streaks).

        The harness's episode loop calls it when it drops finished envs from the batch it
        steps (:func:`torchrl_bpr.rollout.play_episodes`), so each env's state stays its own.
        """
        if self._carried.ndim > 1:
            self._carried = self._carried[keep]
        if self._exclusion_streak.ndim > 0 and self._exclusion_streak.numel():
            self._exclusion_streak = self._exclusion_streak[keep]

    # -- specs ---------------------------------------------------------------------------
    def _state_specs(self, shape, device) -> dict:
        n, dtype = self.num_tasks, self.prior.dtype
        specs = {
            self.belief_key: Bounded(0.0, 1.0, shape=(*shape, n), dtype=dtype, device=device),
        }
        if self.update_every > 1:
            specs[self._pending_key] = Unbounded(shape=(*shape, n), dtype=dtype, device=device)
            specs[self._count_key] = Bounded(0, self.update_every, shape=(*shape, 1),
                                             dtype=torch.int64, device=device)
        return specs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_order()
        sig, lik = self.likelihood.signal, self.likelihood
        for key, name in ((lik.observation_key, "observation"),):
            spec = observation_spec.get(key, None)
            if spec is None:
                raise KeyError(
                    f"BeliefTransform: the env has no {name} key {key!r}; its observation keys "
                    f"are {list(observation_spec.keys(True, True))}"
                )
            if spec.shape[-1:] != (sig.observation_dim,):
                of = (f"the {lik.family!r} library's likelihood" if lik.family is not None
                      else "the likelihood")
                raise ValueError(
                    f"BeliefTransform: the env's {key!r} spec has shape {tuple(spec.shape)} but "
                    f"{of} was built for observation_dim {sig.observation_dim}: is the env of "
                    f"the library's task family?"
                )
        shape, device = observation_spec.shape, observation_spec.device
        for key, spec in self._state_specs(shape, device).items():
            observation_spec[key] = spec
        observation_spec[self.log_likelihood_key] = Unbounded(
            shape=(*shape, self.num_tasks), dtype=self.prior.dtype, device=device
        )
        return observation_spec

    def _check_order(self) -> None:
        """Warn (:class:`TransformOrderWarning`, once per transform class and key) about the
        transforms of the env's chain that change a key the likelihood reads where the belief
        sees it: the observation after any transform, the reward and next observation after
        those before the belief (:func:`~torchrl_bpr.belief.order.order_conflicts`). Runs
        whenever the env builds its specs, so a transform inserted or appended later is seen
        too."""
        for t, key, where in order_conflicts(self, self.likelihood):
            if (type(t).__name__, key) in self._warned_order:
                continue
            self._warned_order.add((type(t).__name__, key))
            warnings.warn(order_message(t, key, where, self.likelihood), TransformOrderWarning,
                          stacklevel=2)

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        sig, key = self.likelihood.signal, self.likelihood.action_key
        action_spec = input_spec["full_action_spec"].get(key, None)
        if action_spec is None:
            raise KeyError(f"BeliefTransform: the env has no action key {key!r}")
        batch = input_spec.shape
        one_hot_or_box = action_spec.shape == (*batch, sig.action_dim)
        index = sig.discrete and getattr(action_spec, "n", None) == sig.action_dim
        if not (one_hot_or_box or index):
            raise ValueError(
                f"BeliefTransform: the env's action spec {type(action_spec).__name__} with shape "
                f"{tuple(action_spec.shape)} does not fit the likelihood's action_dim "
                f"{sig.action_dim} (discrete={sig.discrete})"
            )
        self._set_action_box(action_spec)
        input_spec = input_spec.clone()
        state = input_spec["full_state_spec"]
        if state is None:
            state = Composite(shape=batch, device=input_spec.device)
        for k, spec in self._state_specs(batch, input_spec.device).items():
            state[k] = spec
        input_spec["full_state_spec"] = state
        return input_spec

    def _set_action_box(self, action_spec) -> None:
        """Keep a continuous action box's bounds: the transition is scored with the action
        projected into them, as gymnasium and MuJoCo apply it."""
        self._action_box_unset = False
        self._keys = None  # the specs were (re)built: the parent may have changed
        self._one_hot_env = self.likelihood.signal.discrete and isinstance(action_spec, OneHot)
        if not self.likelihood.signal.discrete and isinstance(action_spec, Bounded):
            dim = self.likelihood.signal.action_dim
            self._action_low = _unbatched(action_spec.space.low, dim)
            self._action_high = _unbatched(action_spec.space.high, dim)

    # -- reset / step --------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch, device = tensordict_reset.batch_size, tensordict_reset.device
        reset_key = self._env_keys()[0]
        reset = _get_reset(reset_key, tensordict) if tensordict is not None else torch.ones(
            batch, dtype=torch.bool, device=device)
        mask = reset.reshape(*batch, 1)
        prior = self.prior.expand(*batch, self.num_tasks)
        prev = tensordict.get(self.belief_key, None) if tensordict is not None else None
        belief = prior.clone() if prev is None else torch.where(mask, prior, prev)
        if self.carry_over:
            episodic = tensordict is not None and tensordict.get(reset_key, None) is not None
            if episodic and self._carried.shape == belief.shape:
                # The carried record is every env's belief: the reset ones resume where they
                # ended, the others keep theirs even when the input lacks them.
                belief = self._carried.clone()
            self._carried = belief.clone()
        if self._track_exclusion:
            streak = self._exclusion_streak
            self._exclusion_streak = (
                torch.where(reset.reshape(batch), torch.zeros_like(streak), streak)
                if streak.shape == batch else torch.zeros(batch, dtype=torch.int64, device=device))
        tensordict_reset.set(self.belief_key, belief)
        tensordict_reset.set(self.log_likelihood_key, torch.zeros_like(belief))
        if self.update_every > 1:
            pending = tensordict.get(self._pending_key, None) if tensordict is not None else None
            count = tensordict.get(self._count_key, None) if tensordict is not None else None
            zeros = torch.zeros_like(belief)
            tensordict_reset.set(self._pending_key,
                                 zeros if pending is None else torch.where(mask, zeros, pending))
            zero_count = torch.zeros((*batch, 1), dtype=torch.int64, device=device)
            tensordict_reset.set(self._count_key, zero_count if count is None else torch.where(
                mask, zero_count, count))
        return tensordict_reset

    _reset_on_native_autoreset = _reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        belief = tensordict.get(self.belief_key, None)
        if belief is None:
            raise KeyError(
                f"BeliefTransform: {self.belief_key!r} is missing from the input tensordict; "
                "reset the env first (env.reset()) or pass the tensordict returned by it"
            )
        if self._action_box_unset:  # specs are built lazily: the env may step before
            parent = self.parent
            if parent is not None:
                self._set_action_box(parent.full_action_spec.get(self.likelihood.action_key, None))
        reward_key, next_observation_key = self._next_keys()
        transition = (tensordict.get(self.likelihood.observation_key),
                      tensordict.get(self.likelihood.action_key),
                      None if reward_key is None else next_tensordict.get(reward_key, None),
                      None if next_observation_key is None
                      else next_tensordict.get(next_observation_key, None))
        if self.update_every == 1:
            belief, log_lik = self._update(belief, *transition)
            next_tensordict.set(self.log_likelihood_key, log_lik)
            next_tensordict.set(self.belief_key, belief)
            return next_tensordict
        done = next_tensordict.get(_strip_next(self._env_keys()[1]), None)
        belief, log_lik, pending, count = self._update_checked(
            belief, *transition, tensordict.get(self._pending_key),
            tensordict.get(self._count_key), done)
        next_tensordict.set(self.log_likelihood_key, log_lik)
        next_tensordict.set(self.belief_key, belief)
        next_tensordict.set(self._pending_key, pending)
        next_tensordict.set(self._count_key, count)
        return next_tensordict

    def _update(
        self,
        belief: torch.Tensor,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor | None = None,
        next_observation: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One online step on the transition's tensors: ``(belief after it, log P_j)``, both
        ``[*B, n]``, with every check of the step (``update_every=1``).

        This is what the transform does after each env step, without the tensordicts: the
        harness's fast episode loop (:func:`torchrl_bpr.rollout.play_episodes`) calls it
        directly.
        The carried belief (``carry_over``) and the rule-out streaks advance as in the step.

        The checks cost one host read: the sum of x, y and the posterior (and, for a one-hot
        action, whether it is valid) must be finite; otherwise the step is redone with each
        check on its own, which names the bad input (or, with ``on_nonfinite="skip"``, keeps
        the belief of the envs whose transition is not finite).
        """
        if self.update_every != 1:
            raise ValueError("BeliefTransform._update is the update_every=1 step; with "
                             f"update_every={self.update_every} the blocks need the env's done")
        if self._track_exclusion:  # a prior with zeros: the streaks need their own checks
            return self._update_checked(belief, observation, action, reward, next_observation,
                                        depth=2)[:2]
        lik = self.likelihood
        action = self._applied_action(action, observation.shape[:-1])
        x, y = lik.transition_xy(observation, action, reward, next_observation, check_one_hot=False)
        log_lik = self._log_likelihood(x, y).to(belief.dtype)
        posterior = self._bayes(belief, log_lik)
        # NaN or inf in x or y, a NaN or +inf likelihood and an incoming belief that is not a
        # distribution all make this sum non-finite (the posterior is NaN for the last two); so
        # does an invalid one-hot action.
        one_hot = lik.signal.discrete and lik.signal.is_one_hot(action, belief.shape[:-1])
        if posterior.device.type == "cpu":  # a read costs less than an op
            total = x.sum().item() + y.sum().item() + posterior.sum().item()
            if one_hot and not lik.signal.valid_one_hot(action).all().item():
                total = math.nan
        else:  # one host sync
            total = x.sum() + y.sum() + posterior.sum()
            if one_hot:
                total = total / lik.signal.valid_one_hot(action).all()
            total = total.item()
        if not math.isfinite(total):
            return self._update_checked(belief, observation, action, reward, next_observation,
                                        depth=2)[:2]
        if self.carry_over:
            self._buffers["_carried"] = posterior  # a buffer: skips Module.__setattr__
        return posterior, log_lik

    def _log_likelihood(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``log P_j`` of ``[*B, d]`` x and y (the module's own ``_log_likelihood_xy`` for a
        ``[B, d]`` batch, without the reshapes)."""
        lik = self.likelihood
        if x.ndim == 2 and self._plain_xy:
            return lik._log_likelihood_xy(x, y)
        return lik.log_likelihood_xy(x, y)

    @property
    def _plain_xy(self) -> bool:
        """Whether the likelihood's ``log_likelihood_xy`` is the base class's (reshapes around
        ``_log_likelihood_xy``), so that a 2-D batch can skip it."""
        return ("log_likelihood_xy" not in vars(self.likelihood)
                and type(self.likelihood).log_likelihood_xy is TransitionLikelihood.log_likelihood_xy)

    def _next_keys(self) -> tuple[NestedKey | None, NestedKey | None]:
        """The reward and next-observation keys inside the step's next tensordict (``None``
        where the signal does not use them)."""
        keys = self._next_key_cache
        if keys is None or keys[0] is not self.likelihood:
            lik = self.likelihood
            keys = (lik, _strip_next(lik.reward_key) if lik.signal.uses_reward else None,
                    _strip_next(lik.next_observation_key) if lik.signal.uses_next_observation
                    else None)
            self._next_key_cache = keys
        return keys[1], keys[2]

    def _update_checked(self, belief, observation, action, reward, next_observation,
                        pending=None, count=None, done=None, *, depth=1):
        """One step with each check on its own: ``(belief, log P_j, pending, count)``.

        ``depth``: the frames from here up to ``_step``, so that its warnings name the frame
        they always named."""
        lik = self.likelihood
        log_lik, ok = self._score(observation, action, reward, next_observation, belief.dtype,
                                  stacklevel=3 + depth)
        top = log_lik.max()  # NaN propagates through max
        checks = [torch.isnan(top) | (top == float("inf")),
                  ~((belief.sum(-1) > 0) & (belief >= 0).all(-1)).all()]
        one_hot = lik.signal.discrete and lik.signal.is_one_hot(action, belief.shape[:-1])
        if one_hot:
            valid = lik.signal.valid_one_hot(action)
            checks.append(~valid.all())
        if self._track_exclusion:
            checks.append(self._exclusion_check(belief, log_lik))
        flags = torch.stack(checks).tolist()  # one host sync for every check
        if one_hot and flags.pop(2):
            raise lik.signal.one_hot_error(action, valid)
        if flags[0]:
            raise ValueError(f"the likelihood returned NaN or +inf for finite inputs: {log_lik}")
        if flags[1]:
            raise ValueError(
                f"BeliefTransform: the incoming {self.belief_key!r} is not a distribution (a row "
                "sums to 0, is NaN or has a negative entry); pass the tensordict returned by "
                "the env's reset or step")
        if len(flags) > 2 and flags[2]:
            self._warn_exclusion(stacklevel=3 + depth)
        belief, pending, count = self._advance(belief, log_lik, ok, pending, count, done)
        if self.carry_over:
            self._carried = belief
        return belief, log_lik, pending, count

    def _score(self, observation, action, reward, next_observation, dtype, stacklevel=3):
        """``log P_j`` of the transitions (``[*B, n]``) and the mask of the finite ones (``None``
        when all are), the action projected into the env's box."""
        lik = self.likelihood
        action = self._applied_action(action, observation.shape[:-1])
        x, y = lik.transition_xy(observation, action, reward, next_observation,
                                 check_one_hot=False)
        ok = None
        if not torch.isfinite(x.sum() + y.sum()):  # one reduction on the common path
            ok = self._finite_rows(observation, action, reward, next_observation,
                                   stacklevel=stacklevel)  # names the keys
        log_lik = self._log_likelihood(x, y).to(dtype)
        if ok is not None:
            log_lik = torch.where(ok.unsqueeze(-1), log_lik, torch.zeros_like(log_lik))
        return log_lik, ok

    def _applied_action(self, action: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        """``action`` as the env applies it: a continuous one projected into the action box;
        a form the env would apply as another action than the one scored is refused."""
        sig = self.likelihood.signal
        if sig.discrete:
            if self._one_hot_env and not sig.is_one_hot(action, batch):
                raise ValueError(
                    f"BeliefTransform: the env takes one-hot actions of {sig.action_dim} entries "
                    f"(a OneHot spec), but the action has shape {tuple(action.shape)} and dtype "
                    f"{action.dtype} for batch {tuple(batch)}: the env would not apply it as the "
                    "index it reads as; pass a one-hot action (torch.nn.functional.one_hot)")
            return action
        if not action.is_floating_point():
            raise ValueError(
                f"BeliefTransform: a continuous action must be a floating-point tensor, got "
                f"dtype {action.dtype} (shape {tuple(action.shape)})")
        if self._action_low.numel():
            action = torch.clamp(action, self._action_low.to(action), self._action_high.to(action))
        return action

    def _advance(self, belief, log_lik, ok, pending, count, done):
        """One step of the filter, online and offline: ``(belief, pending, count)`` after it."""
        if self.update_every == 1:
            updated = self._bayes(belief, log_lik)
            # A skipped (non-finite) transition leaves the belief exactly as it was.
            return (updated if ok is None else torch.where(ok.unsqueeze(-1), updated, belief),
                    None, None)
        # N0 > 1: multiply the block's likelihoods, update on the N0-th step or at episode end.
        pending = pending + log_lik
        count = count + 1
        apply = count >= self.update_every
        if done is not None:
            apply = apply | done.reshape(count.shape).bool()
        if ok is not None:  # a skipped transition neither counts nor updates
            apply = apply & ok.reshape(count.shape)
        belief = torch.where(apply, self._bayes(belief, pending), belief)
        return (belief, torch.where(apply, torch.zeros_like(pending), pending),
                torch.where(apply, torch.zeros_like(count), count))

    def _env_keys(self) -> tuple[NestedKey, NestedKey]:
        """The parent env's reset key and done key (``"_reset"``, ``"done"`` for a plain env)."""
        if self._keys is None:
            parent = self.parent
            reset_keys = list(getattr(parent, "reset_keys", None) or ["_reset"])
            done_keys = list(getattr(parent, "done_keys", None) or ["done"])
            done = next((k for k in done_keys if _last(k) == "done"), done_keys[0])
            self._keys = (reset_keys[0], ("next", *_as_tuple(done)))
        return self._keys

    def _bayes(self, belief: torch.Tensor, log_lik: torch.Tensor) -> torch.Tensor:
        return bayes_update(belief, log_lik, prior=self.prior, evidence_cap=self.evidence_cap,
                            floor=self.floor, temperature=self.temperature)

    def _exclusion_check(self, belief: torch.Tensor, log_lik: torch.Tensor) -> torch.Tensor:
        """Advance the per-env streak of steps that ruled-out tasks fit better; True when a
        streak reaches :data:`EXCLUSION_PATIENCE` (a 0-d bool tensor, no host sync)."""
        self._exclusion_streak, reached = advance_streak(self._exclusion_streak, belief,
                                                         log_lik)
        return reached

    def _warn_exclusion(self, stacklevel: int = 3) -> None:
        if self._warned_exclusion:
            return
        self._warned_exclusion = True
        warnings.warn(exclusion_message(), stacklevel=stacklevel)

    def _finite_rows(self, *tensors: torch.Tensor | None, stacklevel: int = 3
                     ) -> torch.Tensor | None:
        """None when every entry is finite, else a ``[*B]`` mask of the finite rows (or raise)."""
        names = ("observation", "action", "reward", "next observation")
        batch = tensors[0].shape[:-1]
        rows = torch.ones(batch, dtype=torch.bool, device=tensors[0].device)
        bad_keys = []
        for name, t in zip(names, tensors):
            if t is None:
                continue
            finite = torch.isfinite(t.reshape(*batch, -1).double()).all(-1)
            if not finite.all():
                bad_keys.append(name)
                rows &= finite
        if not bad_keys:  # the sum overflowed but every value is finite
            return None
        message = (
            f"BeliefTransform: NaN or inf in the transition's {', '.join(bad_keys)} "
            f"({int((~rows).sum())} of {rows.numel()} envs)"
        )
        if self.on_nonfinite == "raise":
            raise ValueError(message + "; pass on_nonfinite='skip' to keep the belief unchanged")
        warnings.warn(message + ": the belief of those envs is left unchanged",
                      stacklevel=stacklevel)
        return rows

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The belief along a stored rollout, offline (as :class:`~torchrl.envs.RewardSum` does).

        ``tensordict`` has a dimension named ``"time"`` (what ``env.rollout`` returns) and the
        likelihood's keys. Writes ``belief`` (before each step), ``("next", belief)`` and
        ``("next", log_likelihood_key)``, exactly as the transform would have online: the
        belief starts at the prior, and at every ``("next", "done")`` it returns to the prior
        (or, with ``carry_over``, goes on). All steps are scored in one batched call of the
        likelihood. The actions are scored as stored, projected into the action box when the
        transform sits on an env. The rule-out warning is online only.

        Examples:
            >>> import torch
            >>> from torchrl.envs import GymEnv, TransformedEnv
            >>> from torchrl_bpr import BeliefTransform, GPTransitionLikelihood, TransitionSignal
            >>> env = GymEnv("Pendulum-v1")
            >>> _ = env.set_seed(0)
            >>> data = env.rollout(40)
            >>> sig = TransitionSignal(3, 1, targets=("reward",))
            >>> gp = GPTransitionLikelihood.from_datasets(sig, [data[:20], data[20:]])
            >>> offline = BeliefTransform(gp)(data.clone())
            >>> offline["next", "belief"].shape
            torch.Size([40, 2])
        """
        return filter_rollout(self, tensordict)


def _unbatched(bound: torch.Tensor, dim: int) -> torch.Tensor:
    """``[dim]`` when every batch row of an action bound agrees (a batched env's box), else as is."""
    rows = bound.reshape(-1, dim)
    return rows[0].clone() if bool((rows == rows[0]).all()) else bound.clone()


def _prior_tensor(config: BeliefConfig, n: int, dtype: torch.dtype, device) -> torch.Tensor:
    """The ``[n]`` prior of ``config`` (uniform when it has none) in ``dtype``."""
    if config.prior is None:
        prior = torch.full((n,), 1.0 / n, dtype=dtype)
    else:
        prior = torch.as_tensor(config.prior, dtype=dtype, device=device)
    if prior.shape != (n,) or not torch.isfinite(prior).all() or (prior < 0).any() or (
        prior.sum() <= 0
    ):
        raise ValueError(
            f"prior must be {n} non-negative finite numbers with a positive sum, got {prior}"
        )
    return prior
