"""A plain install works: the wheel, installed into a fresh venv, runs from anywhere.

The wheel is built from a copy of the checkout, installed (without dependencies) into a
new venv whose dependencies are the running environment's (a .pth adds its
site-packages: no download), and ``qgc-sim`` and ``qgc-analyze`` run from a directory
outside both, with no PYTHONPATH: their default scenario must come from the wheel (its
package data, or its ``share/`` through the ament index), not from the source tree.
"""
from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

from graph_util import REPO
from quad_geometric_control.core.closed_loop import metrics_from_log, run_closed_loop
from quad_geometric_control.core.params import load_scenario
from test_bag_analysis import _messages_of_offline_run, _scenario, _write_bag

pytestmark = pytest.mark.slow


def _run(cmd, cwd, env, timeout=600) -> subprocess.CompletedProcess:
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0, f'{cmd}\n{r.stdout}\n{r.stderr}'
    return r


def _can_build_offline() -> bool:
    """setuptools builds wheels itself from 70.1 on; before, it needs the wheel package."""
    import setuptools
    try:
        import wheel  # noqa: F401
        return True
    except ImportError:
        return tuple(int(x) for x in setuptools.__version__.split('.')[:2]) >= (70, 1)


@pytest.fixture(scope='module')
def installed(tmp_path_factory):
    base = tmp_path_factory.mktemp('install')
    src = base / 'src'
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        '.venv*', '.git', 'out', 'build', 'install', 'log', '*.egg-info', '__pycache__'))
    env = {k: v for k, v in os.environ.items()
           if k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH', 'PYTHONHOME')}
    isolation = [] if _can_build_offline() else ['--use-pep517']   # else: downloads
    _run([sys.executable, '-m', 'pip', 'wheel', '-q', '--no-deps', *(
        ['--no-build-isolation'] if not isolation else isolation), '-w', base / 'dist',
        src], cwd=base, env=env)
    (whl,) = (base / 'dist').glob('quad_geometric_control-*.whl')
    venv = base / 'venv'
    _run([sys.executable, '-m', 'venv', '--without-pip', venv], cwd=base, env=env)
    py = venv / 'bin' / 'python'
    _run([sys.executable, '-m', 'pip', '--python', py, 'install', '-q', '--no-deps',
          '--no-index', whl], cwd=base, env=env)
    # the dependencies: this environment's site-packages, after the venv's own
    venv_site = Path(_run([py, '-c', 'import sysconfig; print(sysconfig.get_path("purelib"))'],
                          cwd=base, env=env).stdout.strip())
    (venv_site / '_qgc_test_deps.pth').write_text(
        ''.join(f'import site; site.addsitedir({d!r})\n' for d in site.getsitepackages()))
    elsewhere = base / 'elsewhere'
    elsewhere.mkdir()
    return venv, py, env, elsewhere


def _where(py, env, cwd, code) -> str:
    return _run([py, '-c', code], cwd=cwd, env=env).stdout.strip()


def test_the_installed_package_is_the_wheels_and_carries_the_configs(installed):
    venv, py, env, cwd = installed
    pkg = _where(py, env, cwd, 'import quad_geometric_control as q; print(q.__file__)')
    assert pkg.startswith(str(venv)), pkg              # not the checkout, not the editable
    cfg = _where(py, env, cwd, 'from quad_geometric_control.configs import config_path;'
                               'print(config_path("paper_helix.yaml"))')
    assert cfg == str(Path(pkg).parent / 'config' / 'paper_helix.yaml')   # package data
    # with the ament index (a sourced ROS environment): the wheel's share/ comes first
    ament = dict(env, AMENT_PREFIX_PATH=str(venv))
    cfg = _where(py, ament, cwd, 'from quad_geometric_control.configs import config_path;'
                                 'print(config_path("paper_helix.yaml"))')
    assert cfg == str(venv / 'share' / 'quad_geometric_control' / 'config' /
                      'paper_helix.yaml')
    assert Path(cfg).read_text() == (REPO / 'config' / 'paper_helix.yaml').read_text()


def test_qgc_sim_and_qgc_analyze_run_from_another_directory(installed, tmp_path):
    venv, py, env, cwd = installed
    env = dict(env, MPLBACKEND='Agg')
    bin_ = venv / 'bin'
    # qgc-sim with a config named, not a path: found in the installed package
    _run([bin_ / 'qgc-sim', 'paper_helix.yaml', '--out', 'sim'], cwd=cwd, env=env)
    sim = json.loads((cwd / 'sim' / 'metrics.json').read_text())
    paper = load_scenario(REPO / 'config' / 'paper_helix.yaml')
    log, _ = run_closed_loop(paper)
    want = metrics_from_log(log, paper.sim.h, paper.sim.steps)
    assert sim['steps'] == want['steps']            # the offline run of the same file
    assert sim['final_position_error_m'] == pytest.approx(want['final_position_error_m'],
                                                          abs=1e-9)
    assert list((cwd / 'sim').glob('*.png'))
    # qgc-analyze with its default scenario (the installed paper_helix.yaml)
    sc = _scenario(0.5)
    log, msgs = _messages_of_offline_run(sc)
    _write_bag(tmp_path / 'bag', 'mcap', msgs)
    _run([bin_ / 'qgc-analyze', tmp_path / 'bag', '--out', 'an', '--no-plots'], cwd=cwd,
         env=env)
    got = json.loads((cwd / 'an' / 'metrics.json').read_text())
    want = metrics_from_log(log, sc.sim.h, sc.sim.steps)
    assert got['steps'] == want['steps'] == 50
    assert got['final_position_error_m'] == pytest.approx(want['final_position_error_m'],
                                                          abs=1e-9)
