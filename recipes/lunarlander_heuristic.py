"""How hard is each LunarLander task? Gymnasium's hand-written lander controller, per power.

    python recipes/lunarlander_heuristic.py --episodes 20 --out docs/results/heuristic-lunarlander/results.json

``gymnasium.envs.box2d.lunar_lander.heuristic`` computes the engine command it wants applied;
here the agent commands ``clip(wanted - power, -1, 1)``, so the engines receive the wanted
command wherever the task's power lets them (``LunarLanderPowerEnv``: the engines get
``clip(command + power, -1, 1)``). With ``power = (0, 0.5)`` no command reaches the left
booster (gymnasium fires a booster only for ``|lateral| > 0.5``), so the controller cannot
rotate back one way; with ``(0, 0.45)`` a command of ``-1`` still does. The numbers are the
controller's return in each of the paper's source, near-target and far-target powers,
episodes seeded ``0 .. episodes-1``. Where the power only shifts the command range the
controller uses (main ``+0.5``; lateral ``0.45``) it lands as in ``LunarLander-v3``; where the
power takes a part of an engine's range away (main ``-0.5``: at most 75% thrust; lateral
``>= 0.5``: no left booster) it does not, which says how far apart tasks that are close in
parameter are, not what a learned policy can reach (TD3 solves main ``-0.5``).
"""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from gymnasium.envs.box2d.lunar_lander import heuristic

from torchrl_bpr._io import atomic_write_text
from torchrl_bpr.envs import LunarLanderPowerEnv, get_domain
from torchrl_bpr.experiments import cli
from torchrl_bpr.experiments.cli import arg


@dataclasses.dataclass(frozen=True)
class Args:
    """The flags."""

    episodes: int = arg(20, "episodes per power, seeded 0 .. episodes-1", type=cli.positive_int)
    out: Path | None = arg(None, "JSON file to write the result to", type=cli.output_file,
                           default_text="none")


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, __doc__)


def controller_returns(power, episodes: int) -> list[float]:
    env = LunarLanderPowerEnv(power=power)
    shift = np.asarray(power, dtype=np.float64)
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        total = 0.0
        for _ in range(get_domain("lunarlander").max_steps):  # the registered TimeLimit
            command = np.clip(heuristic(env, obs) - shift, -1.0, 1.0).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(command)
            total += float(reward)
            if terminated or truncated:
                break
        returns.append(total)
    env.close()
    return returns


def main(argv=None) -> dict:
    args = parse_args(argv)

    # 1. every power of the family's tasks, sources first, each once
    domain = get_domain("lunarlander")
    powers = [tuple(t["power"]) for t in domain.sources + domain.near_targets + domain.far_targets]

    # 2. the controller's returns in each
    rows = []
    for power in dict.fromkeys(powers):
        returns = controller_returns(power, args.episodes)
        rows.append({
            "power": list(power),
            "mean_return": float(np.mean(returns)),
            "min_return": float(np.min(returns)),
            "episodes_at_least_200": int(sum(r >= 200 for r in returns)),
            "returns": returns,
        })
        print(f"power {power}: mean {rows[-1]['mean_return']:.1f}, "
              f"{rows[-1]['episodes_at_least_200']}/{args.episodes} episodes >= 200")

    # 3. the result
    result = {"episodes": args.episodes, "powers": rows,
              "command": "python " + " ".join([sys.argv[0], *(argv or sys.argv[1:])])}
    if args.out is not None:
        atomic_write_text(args.out, json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
