"""The `crowdfm` command line. Each subcommand is a typed function parsed by tyro (one CLI library for the
whole project); modules are imported only for the command being run, so `crowdfm --help` is instant.

Errors of the `CrowdFMError` family (bad input) print as one line and exit with status 2.
"""

from __future__ import annotations

import importlib
import importlib.util
import signal
import sys
import threading

COMMANDS: dict[str, tuple[str, str]] = {
    # name: ("module:function", one-line help)
    "demo": ("crowdfm.eval.demo:demo", "run the shipped planner in a crowded world and write results, trace, animation"),
    "run": ("crowdfm.eval.runner:run", "closed-loop episodes of one planner in one world"),
    "bench": ("crowdfm.eval.bench:bench", "a benchmark suite or sweep (resumable): every run, the tables and plots"),
    "archive": ("crowdfm.eval.archive:archive", "a trace-free copy of a bench or run folder (to commit), that resumes"),
    "worlds": ("crowdfm.sim.scenario:worlds_command", "list the named worlds found on the scenario path"),
    "planners": ("crowdfm.planning.base:planners_command", "list the registered planners"),
    "generate-data": ("crowdfm.data.generate:generate_data", "make the expert dataset (resumable shards)"),
    "inspect-data": ("crowdfm.data.inspect:inspect_data", "summarise an expert dataset and plot samples"),
    "train-flow": ("crowdfm.train.flow:train_flow", "train the flow model on an expert dataset"),
    "eval-flow": ("crowdfm.eval.flow_quality:eval_flow", "flow model quality on the validation split"),
    "train-crowdsurfer": ("crowdfm.train.crowdsurfer:train_crowdsurfer", "train the CrowdSurfer baseline (VQ-VAE, then its prior)"),
    "eval-crowdsurfer": ("crowdfm.eval.crowdsurfer_quality:eval_crowdsurfer", "CrowdSurfer model quality on the validation split"),
    "quantize-checkpoint": ("crowdfm.models.quantize:quantize_checkpoint", "an int8 copy of a checkpoint folder (a few MB; loads like the float one)"),
    "train-scorer": ("crowdfm.train.scorer:train_scorer", "train the learned scorer on human trajectories"),
    "train-drl-vo": ("crowdfm.train.drl_vo:train_drl_vo", "train the DRL-VO baseline with PPO (resumable; needs crowdfm[rl])"),
    "hlp": ("crowdfm.eval.hlp:hlp", "human-likeness (HLP) of selectors on human trajectories"),
    "ros-node": ("crowdfm.ros.node:ros_node", "a planner as a ROS 1 node: scan, odom, people, goal in; cmd_vel out"),
    "ros-sim": ("crowdfm.ros.sim:ros_sim", "the simulator as a ROS 1 robot: scan, odom, people, clock; takes cmd_vel"),
    "ros-setup": ("crowdfm.ros.setup:ros_setup", "make this environment see Debian's ROS 1 Python packages"),
}


def _usage() -> str:
    lines = ["usage: crowdfm COMMAND [options]   (crowdfm COMMAND --help for its options)", "", "commands:"]
    for name, (target, help_) in COMMANDS.items():
        module = target.split(":")[0]
        if importlib.util.find_spec(module) is not None:
            lines.append(f"  {name:<15} {help_}")
    return "\n".join(lines)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like a Ctrl-C so that the same clean-up runs (worker processes ended,
    partial files removed): a scheduler's or `kill`'s stop leaves no worker writing after the command is gone."""


def _raise_terminated(signum, frame):
    raise Terminated()


def _terminate_as_interrupt():
    """Make SIGTERM raise `Terminated` in this (main) thread; returns the previous handler, or None when this is
    not the main thread (signals cannot be handled there)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_terminated)


def main(argv: list[str] | None = None) -> int:
    import tyro

    from crowdfm.errors import CrowdFMError

    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS or importlib.util.find_spec(COMMANDS[name][0].split(":")[0]) is None:
        print(f"crowdfm: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module, func = COMMANDS[name][0].split(":")
    fn = getattr(importlib.import_module(module), func)
    previous = _terminate_as_interrupt()
    try:
        result = tyro.cli(fn, args=rest, prog=f"crowdfm {name}")
    except CrowdFMError as e:
        print(f"crowdfm {name}: error: {e}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"crowdfm {name}: terminated (finished work is kept; run again to resume)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"crowdfm {name}: interrupted (finished work is kept; run again to resume)", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return int(result) if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
