"""Key expressions of protocol v1, all under the rig prefix ``powerbeam/<rig>``."""

from __future__ import annotations

import re

ROOT = "powerbeam"
DEFAULT_RIG = "sim"
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_name(kind: str, name: str) -> str:
    """Return ``name`` if it is a valid single key chunk (letters, digits, '_', '-'), else raise ValueError."""
    if not _NAME.match(name or ""):
        raise ValueError(f"invalid {kind} name {name!r}: use letters, digits, '_' and '-' only")
    return name


def prefix(rig: str) -> str:
    return f"{ROOT}/{check_name('rig', rig)}"


def frame(rig: str) -> str:
    """plant -> controller: one sensor frame."""
    return f"{prefix(rig)}/frame"


def latest_frame(rig: str) -> str:
    """Queryable on the plant answering its latest frame (payload and head, as published): a viewer's way to
    see frames at its own rate without receiving every one."""
    return f"{prefix(rig)}/frame/latest"


def command(rig: str) -> str:
    """controller -> plant: one actuator command."""
    return f"{prefix(rig)}/command"


def info(rig: str) -> str:
    """Queryable on the plant answering the rig description."""
    return f"{prefix(rig)}/info"


def status(rig: str, node: str = "*") -> str:
    """Periodic status of a node (``*`` matches all nodes)."""
    return f"{prefix(rig)}/status/{node if node == '*' else check_name('node', node)}"


def alive(rig: str, node: str = "*") -> str:
    """Liveliness token of a node (``*`` matches all nodes)."""
    return f"{prefix(rig)}/alive/{node if node == '*' else check_name('node', node)}"


def control(rig: str, node: str = "controller") -> str:
    """Queryable on a controller taking runtime requests (training on/off, save, load, status)."""
    return f"{prefix(rig)}/control/{check_name('node', node)}"


def everything(rig: str) -> str:
    """All keys of a rig (what the recorder subscribes to)."""
    return f"{prefix(rig)}/**"


def node_of(key: str) -> str:
    """The last chunk of a status or liveliness key: the node name."""
    return key.rsplit("/", 1)[-1]
