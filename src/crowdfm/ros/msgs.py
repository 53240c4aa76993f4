"""Message classes for the people trackers' types, built at run time from the `.msg` text shipped in
`crowdfm/ros/msg/` (so pedsim_ros, people or leg_tracker need not be installed), the way rosbag reads types it
does not know: `genpy.dynamic.generate_dynamic` over the definition and its dependencies. Each type's MD5 sum
(what ROS checks when a publisher and a subscriber connect) is compared with the one pinned in `MD5SUMS`.

Shipped definitions (sources: srl-freiburg/pedsim_ros master, wg-perception/people melodic, angusleigh/leg_tracker):

    pedsim_msgs/AgentStates   Header header, AgentState[] agent_states (pose, twist per agent)
    people_msgs/People        Header header, Person[] people (position, velocity per person)
    leg_tracker/PersonArray   Header header, Person[] people (pose and id per person; no velocity)

Dependencies in std_msgs/geometry_msgs come from the installed ROS message packages.
"""

from __future__ import annotations

import importlib
import re
from functools import lru_cache
from importlib import resources

from crowdfm.errors import ConfigError, CrowdFMError

PEOPLE_TYPES = {
    "pedsim": "pedsim_msgs/AgentStates",
    "people": "people_msgs/People",
    "leg_tracker": "leg_tracker/PersonArray",
}
"""the `people_type` parameter's values and the message type each subscribes"""

MD5SUMS = {
    "pedsim_msgs/AgentStates": "aa81ea94344df8d81e135b65d4d499b1",
    "pedsim_msgs/AgentState": "b47b93bd58ccba0e6f058fd6a71a4915",
    "pedsim_msgs/AgentForce": "dcd8d82cea8453731000bbf59474a5b8",
    "people_msgs/People": "18722f4b8db20cc2369740732357847b",
    "people_msgs/Person": "0b7c0818b76476f3863bd13f4d59f8df",
    "leg_tracker/PersonArray": "7b54bf6148ab21083b85a27eec643002",
    "leg_tracker/Person": "4f334171b5664340c323a1982b554a22",
}
"""the MD5 sum of each shipped type (checked when the classes are built; pinned again in tests/ros). The three
top-level sums are the ones in those packages' generated code."""

_SEPARATOR = "\n" + "=" * 80 + "\n"
_BUILTIN = {"bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
            "float32", "float64", "string", "time", "duration"}


def shipped_text(msg_type: str) -> str | None:
    """The shipped .msg text of `msg_type` ("pkg/Name"), or None when it is not shipped."""
    pkg, name = msg_type.split("/")
    path = resources.files("crowdfm.ros") / "msg" / pkg / f"{name}.msg"
    return path.read_text() if path.is_file() else None


def _installed_text(msg_type: str) -> str:
    """The definition of an installed ROS message type (its class's `_full_text`, without the dependencies)."""
    pkg, name = msg_type.split("/")
    try:
        cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        raise CrowdFMError(f"message type {msg_type} is neither shipped in crowdfm/ros/msg nor installed "
                           f"(apt-get install python3-{pkg.replace('_', '-')})") from None
    return cls._full_text.split(_SEPARATOR)[0]


def _field_types(text: str, pkg: str) -> list[str]:
    """The message types ("pkg/Name") of the fields of a .msg text (constants and builtins skipped)."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or "=" in line:
            continue
        base = re.sub(r"\[\d*\]$", "", line.split()[0])
        if base in _BUILTIN:
            continue
        if base == "Header":
            base = "std_msgs/Header"
        elif "/" not in base:
            base = f"{pkg}/{base}"
        out.append(base)
    return out


def full_text(msg_type: str) -> str:
    """`msg_type`'s definition followed by every dependency's (the `gendeps --cat` form genpy.dynamic reads)."""
    text = shipped_text(msg_type)
    if text is None:
        raise ConfigError(f"message type {msg_type} is not shipped in crowdfm/ros/msg")
    seen, order, todo = {msg_type}, [], list(_field_types(text, msg_type.split("/")[0]))
    while todo:
        dep = todo.pop(0)
        if dep in seen:
            continue
        seen.add(dep)
        dep_text = shipped_text(dep) or _installed_text(dep)
        order.append((dep, dep_text))
        todo.extend(_field_types(dep_text, dep.split("/")[0]))
    return text + "".join(f"{_SEPARATOR}MSG: {dep}\n{dep_text}" for dep, dep_text in order)


@lru_cache(maxsize=None)
def message_class(msg_type: str, check: bool = True):
    """The genpy message class of a shipped type, built from its .msg text; with `check`, its MD5 sum must be
    the pinned one (CrowdFMError otherwise)."""
    try:
        import genpy.dynamic
    except ImportError:
        raise CrowdFMError("genpy is not importable: install python3-genpy (Debian) and run `crowdfm ros-setup`") from None
    classes = genpy.dynamic.generate_dynamic(msg_type, full_text(msg_type))
    cls = classes[msg_type]
    want = MD5SUMS.get(msg_type)
    if check and want and cls._md5sum != want:
        raise CrowdFMError(f"message type {msg_type}: MD5 sum of the shipped definition is {cls._md5sum}, "
                           f"expected {want}")
    return cls


def people_class(people_type: str):
    """The message class that the `people_type` parameter names (a key of PEOPLE_TYPES)."""
    if people_type not in PEOPLE_TYPES:
        raise ConfigError(f"parameter people_type must be one of {', '.join(PEOPLE_TYPES)}, got {people_type!r}")
    return message_class(PEOPLE_TYPES[people_type])


def people_arrays(people_type: str, msg):
    """(ids (P,), positions (P, 2), velocities (P, 2) or None) of a people message, in its header's frame.
    leg_tracker reports no velocity (None: the node estimates it)."""
    import numpy as np

    if people_type == "pedsim":
        items = msg.agent_states
        ids = [a.id for a in items]
        xy = [(a.pose.position.x, a.pose.position.y) for a in items]
        vel = [(a.twist.linear.x, a.twist.linear.y) for a in items]
    elif people_type == "people":
        items = msg.people
        ids = list(range(len(items)))
        xy = [(p.position.x, p.position.y) for p in items]
        vel = [(p.velocity.x, p.velocity.y) for p in items]
    else:
        items = msg.people
        ids = [p.id for p in items]
        xy = [(p.pose.position.x, p.pose.position.y) for p in items]
        vel = None
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return np.asarray(ids, np.int64), xy, None if vel is None else np.asarray(vel, np.float64).reshape(-1, 2)
