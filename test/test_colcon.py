"""ros2-run compatibility: colcon (from PyPI) builds the package as ament_python; the
executables land in <prefix>/lib/quad_geometric_control/ and the configs in
share/quad_geometric_control/config/, found through ament_index_python as `ros2 run` and
launch find them; an installed executable runs from the install tree."""
from __future__ import annotations

import os
import py_compile
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from graph_util import REPO, fresh_domain_id, graph_env

EXECUTABLES = ('guidance', 'position_control', 'attitude_control', 'mixer', 'simulator',
               'recorder', 'mavlink_bridge', 'control_chain')


@pytest.fixture(scope='module')
def install(tmp_path_factory):
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        pytest.fail('colcon is not installed (requirements-dev.txt installs colcon-core)')
    base = tmp_path_factory.mktemp('colcon')
    src = base / 'src'
    shutil.copytree(REPO, src / 'quad_geometric_control',
                    ignore=shutil.ignore_patterns('.venv', '.git', 'out', 'build', 'install',
                                                  'log', '*.egg-info', '__pycache__'))
    r = subprocess.run([str(colcon), '--log-base', str(base / 'log'), 'build', '--base-paths',
                        str(src), '--build-base', str(base / 'build'), '--install-base',
                        str(base / 'install')], cwd=base, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return base / 'install' / 'quad_geometric_control'


@pytest.mark.slow   # the colcon build
def test_executables_where_ros2_run_looks(install):
    libdir = install / 'lib' / 'quad_geometric_control'
    for exe in EXECUTABLES:
        p = libdir / exe
        assert p.is_file() and os.access(p, os.X_OK), f'{p} missing or not executable'


@pytest.mark.slow   # the colcon build
def test_share_found_through_ament_index(install):
    env = dict(os.environ, AMENT_PREFIX_PATH=str(install))
    code = ('from ament_index_python.packages import get_package_share_directory as g;'
            'import os;d=g("quad_geometric_control");'
            'print(sorted(os.listdir(os.path.join(d,"config"))));'
            'print(os.path.isfile(os.path.join(d,"package.xml")))')
    r = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert 'paper_helix.yaml' in r.stdout and 'True' in r.stdout


@pytest.mark.slow   # the colcon build
def test_installed_executable_runs(install):
    site = next(install.glob('lib/python3*/site-packages'))
    domain = fresh_domain_id()
    env = graph_env(domain)
    env['PYTHONPATH'] = str(site)
    cfg = install / 'share' / 'quad_geometric_control' / 'config' / 'paper_helix.yaml'
    p = subprocess.Popen([str(install / 'lib' / 'quad_geometric_control' / 'mixer'),
                          '--ros-args', '--params-file', str(cfg)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=install)
    # up when it is in the graph (not after a fixed sleep: a loaded machine may still be
    # importing numpy after seconds, and SIGINT there is a KeyboardInterrupt traceback)
    assert _node_appears(domain, 'mixer', p, timeout_s=120.0), p.stdout.read()
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=15)
    assert p.returncode == 0, out
    # it ran the installed copy, not the source tree
    r = subprocess.run([sys.executable, '-c', 'import quad_geometric_control as q;print(q.__file__)'],
                       env=env, capture_output=True, text=True, timeout=30, cwd=install)
    assert str(site) in r.stdout


def _node_appears(domain: int, name: str, proc, timeout_s: float) -> bool:
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        probe = Node('colcon_probe', context=ctx)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            if name in probe.get_node_names():
                return True
            time.sleep(0.1)
        return False
    finally:
        rclpy.shutdown(context=ctx)


def test_launch_file_compiles_and_loads():
    path = REPO / 'launch' / 'helix.launch.py'
    py_compile.compile(str(path), doraise=True)
    try:
        import launch_ros  # noqa: F401
    except ImportError:
        pytest.skip('launch_ros is not installed here (no full ROS 2); compiled only')
    import importlib.util
    spec = importlib.util.spec_from_file_location('helix_launch', path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert len(mod.generate_launch_description().entities) >= 6
