"""The optional extras: the light install runs 2-D Navigation and CartPole without MuJoCo or Box2D,
and a family whose simulator is missing says which extra installs it."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from torchrl_bpr import envs
from torchrl_bpr.envs import MissingExtraError

ROOT = Path(__file__).resolve().parent.parent


def _without(monkeypatch, module: str, *cached: str) -> None:
    """Simulate an uninstalled ``module``: importing it fails, and the modules in ``cached``
    (prefixes) are imported again."""
    monkeypatch.setitem(sys.modules, module, None)
    for name in [m for m in sys.modules if m.startswith(cached)]:
        monkeypatch.delitem(sys.modules, name)


def test_lunarlander_without_box2d_names_the_extra(monkeypatch):
    _without(monkeypatch, "Box2D", "gymnasium.envs.box2d", "torchrl_bpr.envs.lunarlander")
    with pytest.raises(MissingExtraError, match=r'LunarLander needs box2d: pip install -e "\.\[box2d\]"'):
        envs.make("lunarlander", power=(0.0, 0.0))
    with pytest.raises(ImportError, match=r"\[box2d\]"):
        envs.LunarLanderPowerEnv  # noqa: B018


@pytest.mark.parametrize("domain, cls, task", [
    ("ant", "AntNavEnv", {"goal": (1.0, 1.0), "gear": 50.0}),
    ("humanoid", "HumanoidNavEnv", {"goal": (0.6, 0.6), "radius": 0.4}),
])
def test_mujoco_family_without_mujoco_names_the_extra(monkeypatch, domain, cls, task):
    _without(monkeypatch, "mujoco", "gymnasium.envs.mujoco", f"torchrl_bpr.envs.{domain}")
    with pytest.raises(MissingExtraError, match=r'needs mujoco: pip install -e "\.\[mujoco\]"'):
        envs.make(domain, **task)
    with pytest.raises(MissingExtraError, match=r"\[mujoco\]"):
        getattr(envs, cls)


LIGHT = textwrap.dedent("""
    import sys
    # As on a plain `pip install -e .`: the simulators of the extras (and pygame) are missing.
    for name in ("mujoco", "Box2D", "pygame", "imageio"):
        sys.modules[name] = None
    import torchrl_bpr
    torchrl_bpr.envs.make("nav2d", goal=(1, 1)).rollout(3)
    torchrl_bpr.envs.make("cartpole", force=5.0, seed=0).rollout(3)
    loaded = sorted(m for m in sys.modules if sys.modules[m] is not None and (
        m.startswith(("gymnasium.envs.mujoco", "gymnasium.envs.box2d", "torchrl_bpr.envs.ant",
                      "torchrl_bpr.envs.humanoid", "torchrl_bpr.envs.lunarlander"))))
    print("loaded:", loaded)
""")


@pytest.mark.slow
def test_nav2d_and_cartpole_need_no_extra():
    """``import torchrl_bpr`` and the nav2d and cartpole envs import neither MuJoCo nor Box2D
    (in a fresh interpreter, where they are made unimportable)."""
    proc = subprocess.run([sys.executable, "-c", LIGHT], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "loaded: []" in proc.stdout
