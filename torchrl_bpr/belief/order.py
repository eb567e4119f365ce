"""The order of an env's transforms around the belief: which of them change what it scores.

The belief reads the observation at t from the root tensordict, after every transform of the
env's chain, and the reward and next observation from the base env's output after the
transforms before it only (see :class:`~torchrl_bpr.BeliefTransform`, "the order of the
transforms"). :func:`order_conflicts` lists the transforms that write one of those keys where
the belief sees it; the transform warns about each with a :class:`TransformOrderWarning`.
"""

from __future__ import annotations

from tensordict import NestedKey, unravel_key
from torchrl.envs.transforms import Compose, DTypeCastTransform, Transform, TransformedEnv

from ..likelihoods.base import TransitionLikelihood
from .keys import _strip_next

__all__ = ["TransformOrderWarning", "order_conflicts", "order_message"]


class TransformOrderWarning(UserWarning):
    """A transform of the env's chain changes a key that the belief's likelihood reads, so the
    belief scores other numbers than its models were fitted on (see
    :class:`~torchrl_bpr.BeliefTransform`, "the order of the transforms")."""


def order_conflicts(belief: Transform, likelihood: TransitionLikelihood
                    ) -> list[tuple[Transform, NestedKey, str]]:
    """``(transform, key, "before" or "after")`` for each transform of the chain of the env
    that ``belief`` sits on that changes ``key``, a key ``likelihood`` reads where the belief
    sees it; none when ``belief`` is on no env."""
    try:
        env = belief.container
    except AttributeError:  # not attached to an env
        return []
    chain = _chain(env) if env is not None else []
    if not any(t is belief for t in chain):
        return []
    observation = unravel_key(likelihood.observation_key)
    read_before = {observation}
    if likelihood.signal.uses_reward:
        read_before.add(unravel_key(_strip_next(likelihood.reward_key)))
    if likelihood.signal.uses_next_observation:
        read_before.add(unravel_key(_strip_next(likelihood.next_observation_key)))
    position = next(i for i, t in enumerate(chain) if t is belief)
    conflicts = []
    for i, t in enumerate(chain):
        if i == position or isinstance(t, DTypeCastTransform):
            continue  # a cast keeps the values (to the precision the models work in)
        where = "before" if i < position else "after"
        for key in sorted(_written_keys(t) & (read_before if i < position else {observation}),
                          key=str):
            conflicts.append((t, key, where))
    return conflicts


def order_message(transform: Transform, key: NestedKey, where: str,
                  likelihood: TransitionLikelihood) -> str:
    """The warning about one of :func:`order_conflicts`."""
    read = ("reads the observation at t after every transform of the chain"
            if key == unravel_key(likelihood.observation_key)
            else f"reads {key!r} after the transforms before it")
    return (
        f"BeliefTransform: {type(transform).__name__} {where} it in the env's transforms "
        f"changes {key!r}, which the likelihood reads (the belief {read}): the belief "
        "then scores other numbers than its models were fitted on. Put the "
        "BeliefTransform first, let the transform write a key of its own "
        "(out_keys=...), or fit the models on transitions of the transformed env")


def _chain(env) -> list[Transform]:
    """Every transform of a ``TransformedEnv``'s chain, innermost first: a base env that is a
    ``TransformedEnv`` itself (``auto_unwrap=False``) contributes its own, nested ``Compose``
    their members."""

    def flat(transform) -> list[Transform]:
        if isinstance(transform, Compose):
            return [t for member in transform.transforms for t in flat(member)]
        return [transform]

    chain: list[Transform] = []
    while isinstance(env, TransformedEnv):
        chain = flat(env.transform) + chain
        env = env.base_env
    return chain


def _written_keys(transform: Transform) -> set[NestedKey]:
    """The keys ``transform`` writes on the way out (its ``out_keys``); none when torchrl
    cannot tell them without the env's specs."""
    try:
        keys = transform.out_keys or []
    except (AttributeError, KeyError, RuntimeError):
        return set()
    return {unravel_key(k) for k in keys}
