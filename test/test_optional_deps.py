"""A node whose pip-only dependency is missing says so in one line and exits 2.

On a ROS install, pymavlink and rosbags come only from pip (package.xml's pip keys). The
import is blocked here in a child process (a meta-path finder that raises
ModuleNotFoundError for the package, as Python does when it is not installed) and the
real entry points (setup.py's ``mavlink_bridge`` and ``recorder``) and ``qgc-bringup``
are run.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from graph_util import CONFIG
from quad_geometric_control.ros.entry import missing_dependency

BLOCK = textwrap.dedent('''
    import importlib.abc, sys
    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split('.')[0] == {blocked!r}:
                raise ModuleNotFoundError(f'No module named {{name!r}}', name=name)
    sys.meta_path.insert(0, Block())
''')


def _run_blocked(blocked: str, code: str, tmp_path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-c', BLOCK.format(blocked=blocked) + code],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)


@pytest.mark.parametrize('executable, blocked', [('mavlink_bridge', 'pymavlink'),
                                                 ('recorder', 'rosbags')])
def test_missing_optional_dependency_is_one_line_and_status_2(tmp_path, executable,
                                                              blocked):
    assert missing_dependency(executable) is None          # installed here
    r = _run_blocked(blocked, textwrap.dedent(f'''
        sys.argv = [{executable!r}]
        from quad_geometric_control.ros import entry
        entry.{executable}()
    '''), tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr                        # no traceback
    assert lines[0].startswith(f'{executable}: ')
    assert f"'{blocked}' is not installed" in lines[0] and f'pip install {blocked}' in lines[0]


def test_bringup_refuses_to_start_a_graph_whose_recorder_cannot_import(tmp_path):
    r = _run_blocked('rosbags', textwrap.dedent(f'''
        from quad_geometric_control.tools import bringup
        sys.exit(bringup.main([{str(CONFIG / 'paper_helix.yaml')!r}, '--out', 'o']))
    '''), tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "qgc-bringup: recorder: the Python package 'rosbags' is not installed" in r.stderr
    assert not (tmp_path / 'o' / 'logs' / 'recorder.log').exists()   # nothing started

