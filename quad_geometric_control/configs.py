"""The package's configuration files (``config/*.yaml``), wherever the package is installed.

The repository's top-level ``config/`` is the only copy in the source tree. Installs get
theirs from it:

* colcon / ament (``colcon build``, a ROS workspace): ``setup.py``'s ``data_files`` put
  it in ``<prefix>/share/quad_geometric_control/config/``, found through the ament index;
* a wheel (``pip install .``): ``setup.py``'s ``build_py`` copies it into the package,
  ``quad_geometric_control/config/`` in site-packages;
* a checkout (editable install, ``PYTHONPATH``): the top-level ``config/`` itself.

:func:`config_path` looks in that order and is what every command with a default
scenario uses (``qgc-analyze``, ``qgc-bench``, ``qgc-compare``, ``qgc-doa``,
``qgc-robustness``, the soak and the rotorpy comparison).
"""
from __future__ import annotations

from pathlib import Path

__all__ = ['config_path', 'config_dirs', 'resolve_scenario', 'PACKAGE']

PACKAGE = 'quad_geometric_control'
_HERE = Path(__file__).resolve().parent


def _ament_dir() -> Path | None:
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(PACKAGE)) / 'config'
    # no ament_index_python, AMENT_PREFIX_PATH unset (OSError), or the package is not in
    # the index (PackageNotFoundError, a KeyError)
    except (ImportError, OSError, LookupError, ValueError):
        return None


def config_dirs() -> list[Path]:
    """The directories searched, in order: ament index, installed package, checkout."""
    dirs = [_ament_dir(), _HERE / 'config']
    if (_HERE.parent / 'package.xml').is_file():      # a checkout, not site-packages
        dirs.append(_HERE.parent / 'config')
    return [d for d in dirs if d is not None]


def config_path(name: str) -> Path:
    """``config/<name>`` of the first location (:func:`config_dirs`) that has it.

    Raises FileNotFoundError listing the places searched."""
    dirs = config_dirs()
    for d in dirs:
        p = d / name
        if p.is_file():
            return p
    raise FileNotFoundError(f'config file {name!r} not found; searched '
                            + ', '.join(str(d) for d in dirs))


def resolve_scenario(arg) -> Path:
    """A scenario argument as a path: an existing file as given, else a bare file name
    (``paper_helix.yaml``) from the package's config/ (:func:`config_path`); anything
    else unchanged, for the caller's "cannot read" error."""
    p = Path(arg)
    if p.is_file() or p.name != str(arg):
        return p
    try:
        return config_path(str(arg))
    except FileNotFoundError:
        return p
