"""The optional dependencies of the env families, and the error that names the missing extra.

``pip install -e .`` installs what 2-D Navigation and CartPole need; LunarLander needs the
``box2d`` extra and Ant and Humanoid the ``mujoco`` extra (``all`` has both). The modules of
those families (:mod:`~torchrl_bpr.envs.lunarlander`, :mod:`~torchrl_bpr.envs.ant`,
:mod:`~torchrl_bpr.envs.humanoid`) import their simulator on import, so that they are imported
only when one of their envs is built or their class is asked for, and their import fails with
a :class:`MissingExtraError` that says what to install.
"""

from __future__ import annotations

__all__ = ["MissingExtraError", "missing_extra"]


class MissingExtraError(ImportError):
    """An env family needs an optional dependency (an extra of ``torchrl-bpr``) that is not
    installed; the message names the extra and the command that installs it."""


def missing_extra(family: str, extra: str, err: BaseException) -> MissingExtraError:
    """The error for ``family``'s failed import of its simulator (``err``), naming ``extra``.

    Examples:
        >>> print(missing_extra("LunarLander", "box2d", ImportError("No module named 'Box2D'")))
        LunarLander needs box2d: pip install -e ".[box2d]" (in the torchrl-bpr checkout; ...
    """
    return MissingExtraError(
        f'{family} needs {extra}: pip install -e ".[{extra}]" (in the torchrl-bpr checkout; '
        f'"[all]" installs every family\'s extra). The import failed with: {err}'
    )
