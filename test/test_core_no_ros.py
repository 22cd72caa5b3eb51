"""The core library has no ROS dependency (STYLE.md habit 1).

Every module of ``quad_geometric_control.core`` is imported in a fresh interpreter in
which ``rclpy``, ``rosidl*``, ``builtin_interfaces`` and every ``*_msgs`` / ``*_interfaces``
package are blocked by a ``sys.meta_path`` finder that raises ImportError — so a hidden
or lazy ROS import fails loudly — and a scenario is run end to end there. A static check
of the import statements of every file under core/ backs it up.
"""
import ast
import pkgutil
import subprocess
import sys
import textwrap
from pathlib import Path

import quad_geometric_control.core as core

CORE_DIR = Path(core.__file__).resolve().parent
CONFIG = Path(__file__).resolve().parents[1] / 'config'


def _is_ros(name: str) -> bool:
    top = name.split('.')[0]
    return (top in ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'ament_index_python',
                    'launch', 'launch_ros', 'rosgraph_msgs', 'rosbag2_py')
            or top.startswith(('rosidl', 'rmw'))
            or top.endswith(('_msgs', '_srvs', '_interfaces')))


BLOCKER = textwrap.dedent('''
    import importlib.abc, sys

    def is_ros(name):
        top = name.split('.')[0]
        return (top in ('rclpy', 'rcl_interfaces', 'builtin_interfaces',
                        'ament_index_python', 'launch', 'launch_ros', 'rosgraph_msgs',
                        'rosbag2_py')
                or top.startswith(('rosidl', 'rmw'))
                or top.endswith(('_msgs', '_srvs', '_interfaces')))

    class BlockROS(importlib.abc.MetaPathFinder):
        attempts = []
        def find_spec(self, name, path=None, target=None):
            if is_ros(name):
                BlockROS.attempts.append(name)
                raise ImportError(f'blocked ROS import: {name}')
            return None

    sys.meta_path.insert(0, BlockROS())
''')


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-c', BLOCKER + textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=120)


def test_blocker_really_blocks_ros():
    """The finder itself works: rclpy and a message package are importable normally here
    (the venv has them) but not under the blocker."""
    r = _run('''
        for name in ('rclpy', 'geometry_msgs.msg', 'std_msgs'):
            try:
                __import__(name)
            except ImportError as exc:
                assert 'blocked ROS import' in str(exc), exc
            else:
                raise SystemExit(f'{name} was importable')
        print('blocked')
    ''')
    assert r.returncode == 0, r.stderr
    assert 'blocked' in r.stdout


def test_every_core_module_imports_and_runs_without_ros():
    prefix = 'quad_geometric_control.core.'
    modules = sorted(m.name[len(prefix):] for m in pkgutil.walk_packages(core.__path__, prefix))
    assert {'so3', 'laws.attitude', 'laws.position', 'laws.mixer', 'laws.lee', 'params',
            'metrics', 'closed_loop', 'fleet', 'lgvi', 'trajectory', 'guidance',
            'types'} <= set(modules)
    r = _run(f'''
        import importlib
        import quad_geometric_control.core
        for m in {modules!r}:
            importlib.import_module('quad_geometric_control.core.' + m)
        from quad_geometric_control.core.params import load_scenario
        from quad_geometric_control.core.closed_loop import run_closed_loop
        sc = load_scenario({str(CONFIG / 'paper_helix.yaml')!r})
        log, metrics = run_closed_loop(sc)
        assert metrics['final_position_error_m'] < 0.05, metrics
        assert not BlockROS.attempts, BlockROS.attempts
        leaked = [n for n in sys.modules if is_ros(n)]
        assert not leaked, leaked
        print('ok', len({modules!r}))
    ''')
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith('ok')


def _ros_imports(tree, depth: int = 0):
    """ROS imports in a module's AST: import/from-import of a ROS package, importlib /
    __import__ calls with a literal ROS name, and relative imports leaving core/ (from a
    file ``depth`` packages below core/)."""
    found = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level >= 2 + depth:              # up out of core/, e.g. ..ros
                found.append('.' * node.level + (node.module or ''))
            elif node.level == 0 and node.module:
                names = [node.module]
        elif (isinstance(node, ast.Call) and getattr(node.func, 'attr', getattr(
                node.func, 'id', '')) in ('import_module', '__import__') and node.args
                and isinstance(node.args[0], ast.Constant)):
            names = [str(node.args[0].value)]
        found += [n for n in names if _is_ros(n)]
    return found


def test_no_core_file_imports_ros():
    files = sorted(CORE_DIR.rglob('*.py'))
    assert len(files) >= 12
    offenders = [(f.name, n) for f in files
                 for n in _ros_imports(ast.parse(f.read_text(), filename=str(f)),
                                       len(f.relative_to(CORE_DIR).parts) - 1)]
    assert not offenders, offenders


def test_static_check_would_catch_an_offender():
    """The check is not vacuous: it flags each form of a ROS import."""
    src = ('import rclpy\nfrom geometry_msgs.msg import Pose\nfrom ..ros import qos\n'
           'import importlib\nimportlib.import_module("std_msgs.msg")\nimport numpy\n'
           'from .so3 import hat\n')
    assert _ros_imports(ast.parse(src)) == ['rclpy', 'geometry_msgs.msg', '..ros',
                                            'std_msgs.msg']
    # from core/laws/: ..so3 stays in core, ...ros leaves it
    nested = 'from ..so3 import hat\nfrom ...ros import qos\n'
    assert _ros_imports(ast.parse(nested), depth=1) == ['...ros']
