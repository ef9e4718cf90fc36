"""The Monte Carlo of user observer networks in the robust AI-CBF (``docs/reproduction.md``, "Your own observer
network in the loop").

Four networks a user might plug in, each ``(..., 4) -> (..., 4)`` on the raw state with its last layer zeroed (the
untrained observer is the linear model): the README's recipe (32 Softplus units), a 2 x 64 SiLU MLP, a Gaussian
RBF network (32 centres) and a sine network (32 units). Each runs as ``simulate(cfg, network=...)`` does, through
``aicbf_torch.montecarlo.run_montecarlo(..., network=make)``, in this process.

    python3 scripts/user_observers.py --seeds 0:100
    python3 scripts/user_observers.py --seeds 0:40 --sensor 20mm-20hz

prints one line per network (and the shipped observer) and writes each Monte Carlo folder under ``--out``.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from aicbf_torch.montecarlo import aggregate, parse_seeds
from aicbf_torch.montecarlo.runner import run_montecarlo
from aicbf_torch.sensing.levels import SENSOR_LEVELS


def _zero_last(net: nn.Module, last: nn.Linear) -> nn.Module:
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return net


def readme_recipe() -> nn.Module:
    """The README's network: 4 -> 32 Softplus -> 4."""
    net = nn.Sequential(nn.Linear(4, 32), nn.Softplus(), nn.Linear(32, 4)).double()
    return _zero_last(net, net[2])


def silu_2x64() -> nn.Module:
    """Two hidden layers of 64 SiLU units."""
    net = nn.Sequential(nn.Linear(4, 64), nn.SiLU(), nn.Linear(64, 64), nn.SiLU(), nn.Linear(64, 4)).double()
    return _zero_last(net, net[4])


class RBFNetwork(nn.Module):
    """Gaussian radial basis functions at fixed random centres in a 10 m box, with trainable widths."""

    def __init__(self, centres: int = 32, scale: float = 5.0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.register_buffer("centre", (torch.rand(centres, 4, generator=g, dtype=torch.float64) * 2 - 1) * scale)
        self.log_width = nn.Parameter(torch.full((centres,), math.log(scale), dtype=torch.float64))
        self.out = nn.Linear(centres, 4, dtype=torch.float64)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        d2 = (z.unsqueeze(-2) - self.centre).square().sum(-1)
        return self.out(torch.exp(-d2 / (2 * torch.exp(self.log_width) ** 2)))


class SineNetwork(nn.Module):
    """One hidden layer of 32 sine units."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        self.hidden = nn.Linear(4, width, dtype=torch.float64)
        self.out = nn.Linear(width, 4, dtype=torch.float64)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.out(torch.sin(self.hidden(z)))


NETWORKS: dict[str, Callable[[], nn.Module] | None] = {
    "shipped": None, "readme": readme_recipe, "silu-2x64": silu_2x64, "rbf": RBFNetwork, "sine": SineNetwork,
}


def seeded(make: Callable[[], nn.Module]) -> Callable[[], nn.Module]:
    def fresh() -> nn.Module:
        torch.manual_seed(0)
        return make()

    return fresh


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--family", default="random")
    parser.add_argument("--seeds", default="0:100")
    parser.add_argument("--mode", default="raicbf")
    parser.add_argument("--T", type=float, default=15.0)
    parser.add_argument("--sensor", default="perfect", choices=sorted(SENSOR_LEVELS))
    parser.add_argument("--networks", default=",".join(NETWORKS))
    parser.add_argument("--out", default="runs/user_observers")
    args = parser.parse_args()
    seeds = parse_seeds(args.seeds)
    overrides = dict(SENSOR_LEVELS[args.sensor])
    for name in args.networks.split(","):
        make = NETWORKS[name]
        started = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rows = run_montecarlo(args.family, seeds, [args.mode], Path(args.out) / f"{args.sensor}-{name}", T=args.T,
                                  overrides=overrides, network=None if make is None else seeded(make), chunk_size=50)
        a = aggregate(rows)
        gains = [g for r in rows for g in [(r["metrics"].get("law_step_gain") or {}).get("observer", {})
                                            .get("largest_step_gain")] if g]
        low, high = (100 * v for v in a["collision_ci95"])
        print(f"{name:10s} {args.family} {args.sensor} {args.mode}: scenarios {a['scenarios']}, collisions "
              f"{100 * a['collision_rate']:.1f} % [{low:.1f}, {high:.1f}], "
              f"goals {100 * a['goal_rate']:.1f} %, median time {a['median_time_to_goal']} s, largest raw law step "
              f"gain {max(gains) if gains else '-'}, {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
