"""Helpers for graph tests: real node processes over DDS, one ROS domain per test.

Every test gets its own ROS_DOMAIN_ID and localhost-only discovery, so tests running
side by side (or a developer's own graph) never cross-talk.
"""
from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config'
_counter = itertools.count()


def fresh_domain_id() -> int:
    """A domain id for one test.

    ``QGC_TEST_DOMAIN_BASE`` / ``QGC_TEST_DOMAIN_SPAN`` (e.g. 20 / 10) give a run its own
    range, so several suites on one machine never share a domain; otherwise an id in
    [100, 230) unlikely to be shared with a parallel run.
    """
    base = os.environ.get('QGC_TEST_DOMAIN_BASE')
    if base is not None:
        span = int(os.environ.get('QGC_TEST_DOMAIN_SPAN', '10'))
        return int(base) + next(_counter) % span
    return 100 + (os.getpid() * 7 + next(_counter) * 13) % 130


def graph_env(domain_id: int) -> dict:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    return env


class Graph:
    """Start node modules as subprocesses; always stopped in ``close()``."""

    def __init__(self, domain_id: int, scenario: Path, tmp: Path, namespace: str = ''):
        self.domain_id = domain_id
        self.scenario = Path(scenario)
        self.tmp = Path(tmp)
        self.namespace = namespace
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, module: str, composed: list | None = None,
              **params) -> subprocess.Popen:
        from quad_geometric_control.tools.bringup import NODE_MODULES, node_command
        assert NODE_MODULES[name].endswith(module)
        cmd = node_command(name, str(self.scenario), self.namespace, params,
                           override_dir=self.tmp / 'params', composed=composed)
        log = open(self.tmp / f'{name}{self.namespace.replace("/", "_")}.log', 'wb')
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                             env=graph_env(self.domain_id), start_new_session=True)
        self.procs[name] = p
        return p

    def start_controllers(self, composed: bool = False) -> None:
        """The four chain nodes, as four processes or composed in one (control_chain)."""
        if composed:
            from quad_geometric_control.tools.bringup import CHAIN_NODES
            self.start('control_chain', 'control_chain', composed=list(CHAIN_NODES))
            return
        for name, mod in (('guidance', 'guidance_node'),
                          ('position_control', 'position_control_node'),
                          ('attitude_control', 'attitude_control_node'),
                          ('mixer', 'mixer_node')):
            self.start(name, mod)

    def log(self, name: str) -> str:
        return (self.tmp / f'{name}{self.namespace.replace("/", "_")}.log').read_text(
            errors='replace')

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 5.0
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def spin_until(executor, predicate, timeout_s: float, step_s: float = 0.02) -> bool:
    """Spin ``executor`` until ``predicate()`` is true or the wall-clock timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step_s)
    return predicate()
