"""`crowdfm demo`: one episode of the shipped planner in the package's own crowded world, with its animation."""

from __future__ import annotations

from pathlib import Path

from crowdfm.eval.runner import run

DEFAULT_PLANNER = "crowdfm"
"""the planner the demo runs: the pretrained Crowd-FM planner with the weights shipped in the package"""


def demo(*, out: str = "runs/demo", planner: str = DEFAULT_PLANNER, scenario: str = "plaza", seed: int = 0,
         agents: int | None = None, scenario_dir: str | None = None) -> int:
    """Run one episode of a planner in a crowd and write results.json, the trace and an animated GIF.

    Args:
        out: output folder.
        planner: planner name (see `crowdfm planners`).
        scenario: world name or PEDSIM XML path (`plaza` ships with the package; `cumberland_35` needs the
            PEDSIM files).
        seed: episode seed.
        agents: number of pedestrians (default: the world's own).
        scenario_dir: extra folder searched for named worlds.
    """
    run(planner=planner, scenario=scenario, out=out, episodes=1, seed=seed, agents=agents,
        scenario_dir=scenario_dir, render=True)
    out_dir = Path(out).resolve()
    print(f"results:   {out_dir / 'results.json'}")
    for sub, pattern in (("trace", "traces/*.npz"), ("animation", "renders/*.gif"), ("paths", "paths.png")):
        for p in sorted(out_dir.glob(pattern)):
            print(f"{sub + ':':<10} {p}")
    return 0
