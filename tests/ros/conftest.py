"""Helpers of the ROS tests: a real rosmaster on a free loopback port and `crowdfm ros-*` subprocesses, all killed
at the end. The tests skip with the reason when rospy/rosmaster are not importable (ROS is optional)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def ros_missing() -> str | None:
    """Why the ROS tests cannot run here, or None."""
    for module in ("rospy", "rosmaster", "genpy", "sensor_msgs.msg", "nav_msgs.msg", "geometry_msgs.msg",
                   "visualization_msgs.msg", "diagnostic_msgs.msg", "rosgraph_msgs.msg"):
        try:
            __import__(module)
        except ImportError as e:
            return (f"ROS 1 is not importable ({module}: {e}); apt-get install ros-core python3-rospy ... and run "
                    "`crowdfm ros-setup` (see .ci/run)")
    return None


requires_ros = pytest.mark.skipif(ros_missing() is not None, reason=ros_missing() or "")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Processes:
    """Subprocesses in their own process groups, killed (TERM, then KILL) by `close`."""

    def __init__(self, env: dict, log_dir: Path):
        self.env, self.log_dir, self.procs = env, log_dir, []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "w")
        proc = subprocess.Popen(argv, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append((name, proc, log))
        return proc

    def crowdfm(self, name: str, command: str, *args: str) -> subprocess.Popen:
        return self.start(name, [sys.executable, "-m", "crowdfm.cli", command, *args])

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text() if path.exists() else ""

    def stop(self, proc: subprocess.Popen) -> None:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=3)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout=3)

    def close(self) -> None:
        for _, proc, log in reversed(self.procs):
            self.stop(proc)
            log.close()
        self.procs.clear()


@pytest.fixture(scope="session")
def ros_env(tmp_path_factory):
    """A rosmaster on a free loopback port, and the environment for nodes that use it (yields env)."""
    reason = ros_missing()
    if reason:
        pytest.skip(reason)
    port = free_port()
    log_dir = tmp_path_factory.mktemp("ros")
    env = {**os.environ, "ROS_MASTER_URI": f"http://127.0.0.1:{port}", "ROS_IP": "127.0.0.1",
           "ROS_HOSTNAME": "127.0.0.1", "ROS_HOME": str(log_dir), "ROS_LOG_DIR": str(log_dir),
           "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
           "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    procs = Processes(env, log_dir)
    rosmaster = shutil.which("rosmaster")
    argv = [rosmaster] if rosmaster else [sys.executable, "-c", "import rosmaster; rosmaster.rosmaster_main()"]
    try:
        procs.start("rosmaster", [*argv, "--core", "-p", str(port), "-w", "2"])
        deadline = time.monotonic() + 15
        import rosgraph

        os.environ.update({k: env[k] for k in ("ROS_MASTER_URI", "ROS_IP", "ROS_HOSTNAME", "ROS_HOME", "ROS_LOG_DIR")})
        while not rosgraph.is_master_online(env["ROS_MASTER_URI"]):
            if time.monotonic() > deadline:
                pytest.fail(f"rosmaster did not come up on port {port}: {procs.log('rosmaster')}")
            time.sleep(0.1)
        yield env, procs, log_dir
    finally:
        procs.close()
