"""A bag of ours opens in Foxglove: its own readers decode every message.

The bag is written by the recorder's writer (``BagSink``, what the recorder node writes
with) from the messages of an offline run; ``test/foxglove/decode_mcap.cjs`` reads it with
``@mcap/core`` (CRCs checked), parses each schema with ``@foxglove/rosmsg`` and decodes
each message with ``@foxglove/rosmsg2-serialization``, as Foxglove does. The npm packages
(versions pinned by test/foxglove/package-lock.json) are installed once into a cache
directory outside the repository (``$QGC_NPM_CACHE``, default
``~/.cache/quad_geometric_control/foxglove-<lock hash>``). Skipped where node or npm is
missing.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from test_bag_analysis import H_NS, _messages_of_offline_run, _scenario, _write_bag

HERE = Path(__file__).resolve().parent / 'foxglove'
NPM_TIMEOUT_S = 600


def _node_modules() -> Path:
    node, npm = shutil.which('node'), shutil.which('npm')
    if node is None or npm is None:
        pytest.skip('node/npm not installed: the Foxglove decoding check needs Node.js '
                    '(apt-get install nodejs npm)')
    lock = (HERE / 'package-lock.json').read_bytes()
    cache = Path(os.environ.get('QGC_NPM_CACHE') or
                 Path.home() / '.cache' / 'quad_geometric_control' /
                 f'foxglove-{hashlib.sha256(lock).hexdigest()[:12]}')
    modules = cache / 'node_modules'
    if not (modules / '@mcap' / 'core').is_dir():
        cache.parent.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(dir=cache.parent, prefix='.npm-'))
        for f in ('package.json', 'package-lock.json'):
            shutil.copy(HERE / f, work / f)
        r = subprocess.run([npm, 'ci', '--no-audit', '--no-fund', '--loglevel=error'],
                           cwd=work, capture_output=True, text=True, timeout=NPM_TIMEOUT_S)
        assert r.returncode == 0, f'npm ci failed:\n{r.stdout}\n{r.stderr}'
        shutil.rmtree(cache, ignore_errors=True)
        work.rename(cache)           # complete installs only
    return modules


def test_foxglove_decodes_every_message_of_a_recorded_bag(tmp_path):
    modules = _node_modules()
    sc = _scenario(0.5)
    _, msgs = _messages_of_offline_run(sc)
    bag = tmp_path / 'bag'
    _write_bag(bag, 'mcap', msgs)
    (mcap_file,) = bag.glob('*.mcap')
    r = subprocess.run(['node', str(HERE / 'decode_mcap.cjs'), str(mcap_file)],
                       capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, NODE_PATH=str(modules)))
    out = json.loads(r.stdout.strip().splitlines()[-1]) if r.stdout.strip() else {}
    assert r.returncode == 0 and 'topics' in out, (out.get('error'), r.stderr)
    topics = out['topics']
    # every message written was decoded, on its topic, with its type's schema
    want: dict[str, list[int]] = {}
    for topic, msg in msgs:
        want.setdefault(topic, []).append(msg.header.stamp.sec * 10 ** 9
                                          + msg.header.stamp.nanosec)
    assert sum(t['count'] for t in topics.values()) == len(msgs)
    assert topics['/odom']['schema'] == 'nav_msgs/msg/Odometry'
    assert topics['/rotor_cmd']['schema'] == 'sensor_msgs/msg/JointState'
    for topic, stamps in want.items():
        assert topics[topic]['count'] == len(stamps), topic
        # the decoded header stamps are the ones written: t_k = k h
        assert [int(s) for s in topics[topic]['stamps_ns']] == stamps, topic
        assert stamps == [k * H_NS for k in range(len(stamps))]
    assert topics['/waypoints']['count'] == 0      # a registered, empty topic
