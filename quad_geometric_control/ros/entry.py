"""Entry points of the nodes whose Python dependency is optional on a ROS install.

rosdep installs numpy, scipy, pyyaml and matplotlib as system packages; pymavlink and
rosbags have only pip keys (package.xml), which a user may skip. Without them the
``mavlink_bridge`` and ``recorder`` executables would die on an import traceback; these
entry points print one line naming the missing package and how to install it, and exit
with status 2 (the status of a bad start everywhere in the package).
"""
from __future__ import annotations

import importlib
import sys

# executable -> (node module, the distribution it needs, its import name)
OPTIONAL = {
    'mavlink_bridge': ('quad_geometric_control.ros.mavlink_bridge_node', 'pymavlink',
                       'pymavlink'),
    'recorder': ('quad_geometric_control.ros.recorder_node', 'rosbags', 'rosbags'),
}
INSTALL_HINT = ('pip install {dist} (on Ubuntu 24.04 with a system ROS 2: in a venv '
                'made with --system-site-packages, or PIP_BREAK_SYSTEM_PACKAGES=1; README '
                '"On a machine with ROS 2")')


def missing_dependency(executable: str) -> str | None:
    """The one-line error for ``executable`` if its optional dependency is not
    importable, else None."""
    _, dist, name = OPTIONAL[executable]
    try:
        importlib.import_module(name)
    except ImportError as exc:
        if (getattr(exc, 'name', None) or name).split('.')[0] != name:
            raise               # something else is broken: show it as it is
        return (f'{executable}: the Python package {dist!r} is not installed; '
                + INSTALL_HINT.format(dist=dist))
    return None


def _run(executable: str) -> None:
    message = missing_dependency(executable)
    if message:
        print(message, file=sys.stderr)
        sys.exit(2)
    module = importlib.import_module(OPTIONAL[executable][0])
    sys.exit(module.main())


def mavlink_bridge() -> None:
    """``ros2 run quad_geometric_control mavlink_bridge``."""
    _run('mavlink_bridge')


def recorder() -> None:
    """``ros2 run quad_geometric_control recorder``."""
    _run('recorder')
