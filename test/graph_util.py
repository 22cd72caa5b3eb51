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


def seen_tail(stamps, step_ns: int, last_ns: int | None = None, at_least: int = 20) -> list[int]:
    """The step indices of what a test-side reader received of a stream published once per
    step, checked to be one unbroken run up to the end (``last_ns``, when given).

    A volatile reader receives only what is written after it knows the writer; discovery
    is two-sided and, on a loaded 2-core machine, the reader may learn of the writer more
    than a second after the writer learnt of the reader (so after a start gate opened).
    The head of a run may therefore be missing (CI once saw the last 30 of 200 steps of a
    composed lockstep run, which takes well under a second). Once matched, a reliable
    reader misses nothing: a gap after the first sample is an error, and so is a missing
    end. Callers compare every step that arrived."""
    s = sorted(stamps)
    assert len(s) >= at_least, f'the reader saw {len(s)} samples (< {at_least})'
    assert all(x % step_ns == 0 for x in s), 'a stamp off the step grid'
    idx = [x // step_ns for x in s]
    assert idx == list(range(idx[0], idx[-1] + 1)), \
        f'a gap in what the reader saw: {len(idx)} samples over {idx[0]}..{idx[-1]}'
    if last_ns is not None:
        assert s[-1] == last_ns, f'the last sample is at {s[-1]} ns, not {last_ns}'
    return idx
