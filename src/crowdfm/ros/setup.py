"""`crowdfm ros-setup`: make this Python environment see Debian's ROS 1 packages.

Debian installs rospy & co. for /usr/bin/python3 into /usr/lib/python3/dist-packages. A `.pth` file in this
environment's site-packages whose one line is that folder makes `site` append it to sys.path (Python's documented
`.pth` mechanism, https://docs.python.org/3/library/site.html): after the environment's own packages, so the
environment's numpy, torch, yaml... are found first and Debian's only for what the environment lacks.
"""

from __future__ import annotations

import subprocess
import sys
import sysconfig
from pathlib import Path

from crowdfm.errors import ConfigError

PTH_NAME = "crowdfm_ros_debian.pth"
DEFAULT_DIST_PACKAGES = "/usr/lib/python3/dist-packages"


def pth_path() -> Path:
    """Where the .pth file goes: this interpreter's site-packages (purelib)."""
    return Path(sysconfig.get_paths()["purelib"]) / PTH_NAME


def ros_setup(dist_packages: str = DEFAULT_DIST_PACKAGES, remove: bool = False) -> int:
    """Make this environment see Debian's ROS 1 Python packages (rospy, rosmaster, genpy, the message packages).

    Args:
        dist_packages: the folder holding Debian's rospy (default /usr/lib/python3/dist-packages).
        remove: remove the .pth file instead.
    """
    pth = pth_path()
    if remove:
        pth.unlink(missing_ok=True)
        print(f"removed {pth}")
        return 0
    folder = Path(dist_packages)
    if not (folder / "rospy" / "__init__.py").is_file():
        raise ConfigError(f"dist_packages {dist_packages!r} holds no rospy (apt-get install python3-rospy)")
    pth.write_text(f"{folder}\n")
    check = subprocess.run([sys.executable, "-c", "import numpy, rospy, genpy; print(numpy.__file__)"],
                           capture_output=True, text=True)
    if check.returncode != 0:
        pth.unlink(missing_ok=True)
        raise ConfigError(f"dist_packages {dist_packages!r}: import rospy failed with it on the path "
                          f"({check.stderr.strip().splitlines()[-1] if check.stderr.strip() else check.returncode}); "
                          f"removed {pth}")
    if check.stdout.strip().startswith(str(folder)):
        print(f"warning: numpy comes from {folder} ({check.stdout.strip()}), not this environment: pip install numpy",
              file=sys.stderr)
    print(f"wrote {pth} -> {folder}: rospy is importable here")
    return 0
