"""A recorded bag → the closed-loop log, the paper's figures and the DESIGN §8 metrics.

Works on any rosbag2 bag the recorder writes (MCAP or sqlite3), and on one whose recorder
was killed hard (no metadata.yaml, MCAP without footer): the messages that reached the disk
are read as they are (:func:`read_bag`), and :func:`recover_bag` rewrites such a bag
complete so that rosbags, ``ros2 bag`` and Foxglove open it with its index.

The log (:func:`log_from_bag`) is the dict of ``core.closed_loop.LOG_FIELDS`` (core frame,
NED/FRD, SI), one row per control instant t_k: the distinct ``odom`` header stamps for
which every stage answered (reference, attitude_target, wrench_cmd, rotor_cmd carry the
same stamp in lockstep). Re-published duplicates of a stamp are dropped (the first copy
is kept; copies whose contents differ are counted). Messages are deserialised with rclpy's own
classes and converted with ``ros/wire/conversions.py``; Φ and ω from ``core.laws.attitude
.attitude_errors`` and ``core.so3.principal_angle``; the produced wrench K ω̄² and the
unsaturated K⁻¹[f, τ] from ``core.laws.mixer.Mixer`` — hence the vehicle parameters come from a
scenario file (``--scenario``; default the package's ``config/paper_helix.yaml``).
``s_d_branch`` is not on the wire and is NaN.

A bag of a MAVLink flight (``qgc-bringup --plant mavlink``: PX4 or the test vehicle does
attitude control and mixing, so there is no ``wrench_cmd`` / ``rotor_cmd``) is analysed on
``odom``, ``reference`` and ``attitude_target`` (:data:`MAVLINK_CHAIN`): the rows are the
telemetry stamps all three carry; f is the thrust the bridge sends (eq. 18 on the measured
R), the torque and rotor columns are NaN. Its metrics (:func:`mavlink_metrics`) are the
tracking error and lag (``core.metrics.tracking_metrics``), the attitude target against
the attitude PX4 flew (Φ of eq. 28), the thrust, the odom → attitude_target latency as the
recorder saw it, and, from a ``bridge_stats.json`` beside the bag (``qgc-bringup`` writes
one), the bridge's telemetry-to-setpoint latency and link counters. Rows can be limited to
a window of stamps (``window``) or, by default, to the time the vehicle followed our
setpoints (``offboard_state`` = ``active``, when it was recorded).
"""
from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ['BagMessage', 'BagContents', 'read_bag', 'recover_bag', 'log_from_bag',
           'analyze_bag', 'default_scenario_path', 'AnalysisError', 'mavlink_metrics']

CHAIN = ('odom', 'reference', 'attitude_target', 'wrench_cmd', 'rotor_cmd')
#: the chain of a MAVLink flight: PX4 (or the test vehicle) closes the attitude loop
MAVLINK_CHAIN = ('odom', 'reference', 'attitude_target')


class AnalysisError(ValueError):
    """The bag cannot be analysed; the message says why (missing topic, ambiguity...)."""


@dataclass(frozen=True)
class BagMessage:
    topic: str
    t_ns: int     # receive time (bag timestamp), ns
    raw: bytes    # CDR as recorded


@dataclass
class BagTopic:
    name: str
    msgtype: str
    msgdef: str = ''
    offered_qos: list = field(default_factory=list)


@dataclass
class BagContents:
    """What a bag holds: topics (name → BagTopic), messages in file order, and whether the
    bag was closed properly (``complete``) or read as left by a killed recorder."""

    path: Path
    storage: str
    complete: bool
    topics: dict[str, BagTopic]
    messages: list[BagMessage]

    def counts(self) -> dict[str, int]:
        out = {t: 0 for t in self.topics}
        for m in self.messages:
            out[m.topic] += 1
        return out

    def on(self, topic: str) -> list[BagMessage]:
        return [m for m in self.messages if m.topic == topic]


# -- reading ------------------------------------------------------------------------------
def _storage_file(path: Path) -> tuple[str, Path]:
    for ext, storage in (('.mcap', 'mcap'), ('.db3', 'sqlite3')):
        files = sorted(path.glob(f'*{ext}'))
        if files:
            if len(files) > 1:
                raise AnalysisError(f'{path}: several {ext} files; split bags are not supported')
            return storage, files[0]
    raise AnalysisError(f'{path}: no .mcap or .db3 file in this directory')


def read_bag(path) -> BagContents:
    """Every message of a bag (complete, or as a killed recorder left it)."""
    path = Path(path)
    if path.is_file():
        path = path.parent
    if not path.is_dir():
        raise AnalysisError(f'{path}: not a bag directory')
    if (path / 'metadata.yaml').exists():
        return _read_complete(path)
    storage, file = _storage_file(path)
    return _scan_mcap(path, file) if storage == 'mcap' else _scan_sqlite(path, file)


def _read_complete(path: Path) -> BagContents:
    from rosbags.rosbag2 import Reader
    with Reader(path) as reader:
        topics = {}
        for c in reader.connections:
            topics[c.topic] = BagTopic(c.topic, c.msgtype, c.msgdef.data,
                                       list(c.ext.offered_qos_profiles))
        msgs = [BagMessage(c.topic, int(t), bytes(raw)) for c, t, raw in reader.messages()]
    storage = _storage_file(path)[0]
    return BagContents(path, storage, True, topics, msgs)


def _scan_mcap(path: Path, file: Path) -> BagContents:
    """Records of an MCAP file up to the first incomplete one (a killed writer's file has
    complete chunks, then perhaps a partial one, and no summary or footer)."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from rosbags.rosbag2.metadata import parse_qos
    schemas, channels, topics, msgs = {}, {}, {}, []
    with open(file, 'rb') as fh:
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                    sc = schemas.get(rec.schema_id)
                    qos = rec.metadata.get('offered_qos_profiles', '')
                    topics[rec.topic] = BagTopic(
                        rec.topic, sc.name if sc else '', sc.data.decode() if sc else '',
                        parse_qos(qos) if qos else [])
                elif isinstance(rec, Message):
                    msgs.append(BagMessage(channels[rec.channel_id].topic, int(rec.log_time),
                                           bytes(rec.data)))
        except Exception:  # truncated record or chunk: everything before it is kept
            pass
    return BagContents(path, 'mcap', False, topics, msgs)


def _scan_sqlite(path: Path, file: Path) -> BagContents:
    """Rows committed before the recorder died (sqlite rolls back the open transaction)."""
    from rosbags.rosbag2.metadata import parse_qos
    conn = sqlite3.connect(str(file))
    try:
        defs = dict(conn.execute(
            'SELECT topic_type, encoded_message_definition FROM message_definitions'))
        topics, by_id = {}, {}
        for tid, name, typ, qos in conn.execute(
                'SELECT id, name, type, offered_qos_profiles FROM topics ORDER BY id'):
            topics[name] = BagTopic(name, typ, defs.get(typ, ''), parse_qos(qos))
            by_id[tid] = name
        msgs = [BagMessage(by_id[tid], int(t), bytes(data)) for tid, t, data in conn.execute(
            'SELECT topic_id, timestamp, data FROM messages ORDER BY id')]
    finally:
        conn.close()
    return BagContents(path, 'sqlite3', False, topics, msgs)


def recover_bag(src, dst=None, storage: str | None = None) -> Path:
    """Rewrite a bag (typically one a killed recorder left) as a complete new bag at
    ``dst`` (default ``<src>_recovered``): index, footer, metadata.yaml. Returns dst."""
    from ..ros.bag import BagSink
    contents = read_bag(src)
    dst = Path(dst) if dst is not None else Path(str(contents.path) + '_recovered')
    sink = BagSink(dst, storage or contents.storage)
    try:
        for t in contents.topics.values():
            if t.msgtype not in sink.typestore.fielddefs and t.msgdef:
                from rosbags.typesys import get_types_from_msg
                sink.typestore.register(get_types_from_msg(t.msgdef, t.msgtype))
            conn = sink.writer.add_connection(t.name, t.msgtype, typestore=sink.typestore,
                                              offered_qos_profiles=t.offered_qos)
            sink.connections[t.name], sink.counts[t.name] = conn, 0
        for m in contents.messages:
            sink.write(m.topic, m.t_ns, m.raw)
    except BaseException:
        sink.abort()
        raise
    sink.close()
    return dst


# -- the log ------------------------------------------------------------------------------
def default_scenario_path() -> Path:
    """config/paper_helix.yaml of this install (``configs.config_path``)."""
    from ..configs import config_path
    return config_path('paper_helix.yaml')


def _namespace(contents: BagContents, namespace: str | None) -> str:
    if namespace is not None:
        ns = '/' + namespace.strip('/')
        return '' if ns == '/' else ns
    from ..ros.wire import topics as T
    cands = sorted(t.rsplit('/', 1)[0] for t, bt in contents.topics.items()
                   if t.endswith('/' + T.ODOM.name) and bt.msgtype == T.ODOM.type_name)
    if len(cands) != 1:
        raise AnalysisError(f'{contents.path}: {"no" if not cands else "several"} odom topics '
                            f'({[c + "/odom" for c in cands]}); name one with --namespace')
    return cands[0]


def log_from_bag(contents: BagContents, scenario, namespace: str | None = None):
    """(log dict of LOG_FIELDS arrays, info dict) from a bag's chain topics.

    ``scenario``: a core.params.Scenario (vehicle mass and rotors, step h). ``info``:
    namespace, rows, per-topic raw and distinct-stamp counts, duplicate copies dropped,
    copies that differed, odom stamps without a full answer, waypoints_ned (or None).
    """
    from rclpy.serialization import deserialize_message

    from ..core.laws.attitude import attitude_errors
    from ..core.closed_loop import LOG_FIELDS
    from ..core.laws.mixer import Mixer
    from ..core.plant.vehicle import Plant
    from ..core.so3 import principal_angle
    from ..ros.wire import conversions as cv
    from ..ros.wire import topics as T

    from ..core.laws.position import thrust_magnitude

    ns = _namespace(contents, namespace)
    counts = contents.counts()
    mavlink = all(counts.get(f'{ns}/{n}', 0) == 0 for n in CHAIN[3:])  # declared, unused
    chain = MAVLINK_CHAIN if mavlink else CHAIN
    first: dict[str, dict[int, tuple]] = {}
    raw_counts, differing = {}, {}
    for name in chain:
        topic = f'{ns}/{name}'
        if topic not in contents.topics:
            raise AnalysisError(f'{contents.path}: topic {topic} is not in the bag')
        cls = T.message_class(contents.topics[topic].msgtype)
        by_stamp: dict[int, tuple] = {}
        n = diff = 0
        for m in contents.on(topic):
            n += 1
            msg = deserialize_message(m.raw, cls)
            t = cv.stamp_ns(msg.header.stamp)
            if t in by_stamp:
                # compare contents, not bytes: CDR alignment padding is not initialised
                # by the serialiser, so equal messages can differ in those bytes
                diff += by_stamp[t][0] != m.raw and by_stamp[t][1] != msg
                continue
            by_stamp[t] = (m.raw, msg, m.t_ns)
        first[name], raw_counts[topic], differing[topic] = by_stamp, n, diff
    stamps = sorted(set.intersection(*(set(first[n]) for n in chain)))
    if not stamps:
        raise AnalysisError(f'{contents.path}: no control instant with all of {list(chain)}')
    veh = scenario.vehicle
    mixer = Mixer(veh.rotor)
    lo, hi = mixer.u_min, mixer.u_max
    plant = Plant.from_scenario(scenario)
    rotors, speed = plant.rotors, plant.rotor_speed  # the simulated rotors, at t_0
    N1 = len(stamps)
    log = {k: np.zeros((N1,) + s) for k, s in LOG_FIELDS.items()}
    wf = scenario.flat['shared']['world_frame']     # the frame the graph flew in
    for k, t_ns in enumerate(stamps):
        try:
            state = cv.state_from_odom(first['odom'][t_ns][1], wf)
            ref = cv.flat_from_reference(first['reference'][t_ns][1], wf)
            target = cv.target_from_attitude_msg(first['attitude_target'][t_ns][1],
                                                 veh.mass, wf)
        except cv.MessageError as exc:
            raise AnalysisError(f'{contents.path}: at t = {cv.ns_to_s(t_ns):.3f} s: {exc} '
                                f"(the scenario's world_frame is {wf!r})") from None
        if mavlink:       # the bridge sends f of eq. (18) on the measured R; no mixer here
            f, tau = thrust_magnitude(target.phi_c, state.R, 0.0, np.inf), np.full(3, np.nan)
            omega = w2 = w2_unsat = speed_k = np.full(4, np.nan)
            f_app, tau_app, at_limit = np.nan, tau, False
        else:
            f, tau = cv.wrench_from_msg(first['wrench_cmd'][t_ns][1])
            omega = cv.rotor_speeds_from_msg(first['rotor_cmd'][t_ns][1])
            w2 = omega ** 2
            if rotors is None:
                f_app, tau_app, speed_k = f, tau, np.full(4, np.nan)
            else:
                speed_k = speed
                speed, w_mean = rotors.step(speed, *w2.tolist())
                f_app, *tau_app = rotors.wrench(*w_mean)
            w2_unsat = mixer.K_inv @ np.array([f, tau[0], tau[1], tau[2]])
            at_limit = np.any(np.isclose(w2, lo, rtol=1e-9, atol=0.0) |
                              np.isclose(w2, hi, rtol=1e-9, atol=0.0))
        Q, omega_err = attitude_errors(state.R, state.Omega, target.R_d, target.Omega_d)
        row = {
            't': cv.ns_to_s(t_ns), 'b': state.b, 'v': state.v, 'R': state.R,
            'Omega': state.Omega, 'b_d': ref.b, 'v_d': ref.v, 'a_d': ref.a, 'yaw_d': ref.yaw,
            'R_d': target.R_d, 'Omega_d': target.Omega_d, 'dOmega_d': target.dOmega_d,
            'phi_c': target.phi_c, 'f_cmd': f, 'tau_cmd': tau, 'f_applied': f_app,
            'tau_applied': tau_app, 'rotor_speed': omega, 'omega_sq_unsat': w2_unsat,
            'rotor_speed_plant': speed_k,
            'saturated': float(at_limit or np.any(w2_unsat < lo) or np.any(w2_unsat > hi)),
            'Phi': principal_angle(Q), 'omega_err': omega_err, 'pos_err': state.b - ref.b,
            'vel_err': state.v - ref.v, 's_d_branch': np.nan,
        }
        for name, val in row.items():
            log[name][k] = val
    dt = np.diff(np.array(stamps)) * 1e-9
    info = {
        'bag': str(contents.path), 'storage': contents.storage, 'complete': contents.complete,
        'namespace': ns or '/', 'rows': N1, 'plant': 'mavlink' if mavlink else 'sim',
        'raw_counts': raw_counts,
        'distinct_stamps': {f'{ns}/{n}': len(first[n]) for n in chain},
        'duplicates_dropped': {t: raw_counts[t] - len(first[n])
                               for n, t in ((n, f'{ns}/{n}') for n in chain)},
        'duplicates_differing': differing,
        'odom_stamps_incomplete': len(first[T.ODOM.name]) - N1,
        'stamp_step_s': float(np.median(dt)) if dt.size else None,
        'waypoints_ned': _waypoints(contents, ns, wf),
    }
    # receive times (bag clock) of each row's odom and attitude_target: the chain's
    # latency as the recorder saw it, and the rows' place on the bag's clock
    info['_rx_ns'] = {n: np.array([first[n][t][2] for t in stamps], dtype=np.int64)
                      for n in ('odom', 'attitude_target')}
    h = scenario.sim.h
    if not mavlink and dt.size and np.max(np.abs(dt - h)) > 1e-9:
        info['warning'] = (f'control instants are not every h = {h} s of the scenario '
                           f'(steps between {dt.min():.6f} and {dt.max():.6f} s)')
    return log, info


def _waypoints(contents: BagContents, ns: str, world_frame: str):
    """NED waypoints of the last ``waypoints`` Path in the bag, or None."""
    from rclpy.serialization import deserialize_message

    from ..ros.wire import conversions as cv
    from ..ros.wire import topics as T
    msgs = contents.on(f'{ns}/{T.WAYPOINTS.name}')
    if not msgs:
        return None
    try:
        pts, _, _ = cv.waypoints_from_path(deserialize_message(msgs[-1].raw,
                                                               T.WAYPOINTS.msg_type),
                                           world_frame)
    except cv.MessageError:
        return None
    return pts


# -- a MAVLink flight -------------------------------------------------------------------
def _active_spans(contents: BagContents, ns: str):
    """[(start, end)] bag-clock ns while ``offboard_state`` said ``active`` (the vehicle
    followed our setpoints), or None when the bag has no ``offboard_state``."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    msgs = contents.on(f'{ns}/offboard_state')
    if not msgs:
        return None
    spans, since = [], None
    for m in msgs:
        active = deserialize_message(m.raw, String).data == 'active'
        if active and since is None:
            since = m.t_ns
        elif not active and since is not None:
            spans.append((since, m.t_ns))
            since = None
    if since is not None:
        spans.append((since, max(x.t_ns for x in contents.messages)))
    return spans


def _select_rows(log: dict, rows: np.ndarray) -> dict:
    return {k: v[rows] for k, v in log.items()}


def mavlink_metrics(log: dict, chain_latency_ms=None, bridge_stats: dict | None = None) -> dict:
    """Metrics of a MAVLink flight's log (rows of :func:`log_from_bag`): tracking
    (``core.metrics.tracking_metrics``: RMS, max, lag), the attitude PX4 flew against our
    target (Φ, eq. 28), the thrust the bridge sent, the recorder's odom → attitude_target
    latency (``chain_latency_ms``, per row) and the bridge's own figures when given."""
    from ..core.metrics import tracking_metrics

    t = log['t']
    tr = tracking_metrics(t, log['b'], log['b_d'])
    phi = np.degrees(log['Phi'])
    m = {'plant': 'mavlink', 'steps': int(t.size - 1), 'T_s': float(t[-1] - t[0]),
         'rms_position_error_m': tr['rms_m'], 'max_position_error_m': tr['max_m'],
         'final_position_error_m': float(np.linalg.norm(log['pos_err'][-1])),
         'tracking_lag_s': tr['lag_s'], 'rms_position_error_after_lag_m': tr['rms_after_lag_m'],
         'rms_attitude_error_deg': float(np.sqrt(np.mean(phi ** 2))),
         'max_attitude_error_deg': float(phi.max()),
         'max_thrust_N': float(np.max(log['f_cmd'])), 'mean_thrust_N': float(np.mean(log['f_cmd'])),
         'telemetry_rate_hz': float((t.size - 1) / (t[-1] - t[0])) if t[-1] > t[0] else None}
    if chain_latency_ms is not None and len(chain_latency_ms):
        lat = np.asarray(chain_latency_ms, dtype=float)
        m['chain_latency_median_ms'] = float(np.median(lat))
        m['chain_latency_p99_ms'] = float(np.percentile(lat, 99))
    if bridge_stats:
        for k in ('latency_median_ms', 'latency_p99_ms', 'latency_median_parts_ms', 'mode',
                  'setpoints_sent', 'thrust_saturations', 'targets_rejected', 'link_rx',
                  'thrust', 'health'):
            if k in bridge_stats:
                m[f'bridge_{k}'] = bridge_stats[k]
    return m


# -- the whole analysis ----------------------------------------------------------------------
def recorded_scenario(contents: BagContents, namespace: str | None = None) -> str | None:
    """The scenario file's text the recorder wrote into the bag (``scenario_file``), or
    None when the bag has none."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    ns = _namespace(contents, namespace)
    msgs = contents.on(f'{ns}/scenario')
    return deserialize_message(msgs[0].raw, String).data if msgs else None


def analyze_bag(bag, out_dir, scenario=None, namespace: str | None = None,
                plots: bool = True, window=None) -> dict:
    """Bag → ``out_dir/metrics.json`` (the DESIGN §8 keys of ``qgc-sim``, plus ``bag_*``),
    ``out_dir/results.npz`` (the log), ``out_dir/bag_info.json`` (counts, duplicates,
    namespace, scenario used) and the figures of ``tools.plots.FIGURES``. Returns metrics.

    ``scenario``: a scenario file or a ``core.params.Scenario``; it supplies the vehicle
    (mass, rotors) and the step h. Default: the one the recorder wrote into the bag
    (written out as ``out_dir/scenario.yaml``), else :func:`default_scenario_path`.
    ``window``: (t0, t1) s of the stamps to analyse (default all; a MAVLink flight: the
    time the vehicle followed our setpoints, when ``offboard_state`` was recorded).
    """
    from ..core.closed_loop import metrics_from_log
    from ..core.params import Scenario, load_scenario
    from .plots import write_figures

    contents = read_bag(bag)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = recorded_scenario(contents, namespace) if scenario is None else None
    if isinstance(scenario, Scenario):
        sc, sc_name = scenario, scenario.name
    elif text is not None:
        (out / 'scenario.yaml').write_text(text)
        sc, sc_name = load_scenario(out / 'scenario.yaml'), 'recorded in the bag'
    else:
        sc_path = Path(scenario) if scenario is not None else default_scenario_path()
        sc, sc_name = load_scenario(sc_path), str(sc_path)
    log, info = log_from_bag(contents, sc, namespace)
    rx = info.pop('_rx_ns')
    rows = np.ones(info['rows'], dtype=bool)
    if window is not None:
        t0, t1 = (float(x) for x in window)
        rows &= (log['t'] >= t0) & (log['t'] <= t1)
        info['window_s'] = [t0, t1]
    elif info['plant'] == 'mavlink':
        spans = _active_spans(contents, '' if info['namespace'] == '/' else info['namespace'])
        if spans:
            rows &= np.any([(rx['odom'] >= a) & (rx['odom'] <= b) for a, b in spans], axis=0)
            info['window'] = 'offboard_state active'
    if np.count_nonzero(rows) < 2:
        raise AnalysisError(f'{contents.path}: fewer than 2 control instants in the window'
                            + ('' if window is None else f' {list(window)} s'))
    if not rows.all():
        log = _select_rows(log, rows)
        rx = {k: v[rows] for k, v in rx.items()}
        info['rows_analysed'] = int(np.count_nonzero(rows))
    if info['plant'] == 'mavlink':
        stats_file = Path(bag).parent / 'bridge_stats.json'
        stats = json.loads(stats_file.read_text()) if stats_file.is_file() else None
        metrics = mavlink_metrics(log, (rx['attitude_target'] - rx['odom']) * 1e-6, stats)
    else:
        metrics = metrics_from_log(log, sc.sim.h, log['t'].size - 1)
    metrics['bag_complete'] = contents.complete
    metrics['bag_rows'] = int(log['t'].size)
    metrics['bag_duplicates_dropped'] = int(sum(info['duplicates_dropped'].values()))
    wps = info.pop('waypoints_ned')
    info['waypoints'] = None if wps is None else np.asarray(wps).tolist()
    info['scenario'] = sc_name
    np.savez_compressed(out / 'results.npz', **log)
    (out / 'metrics.json').write_text(json.dumps(metrics, indent=2, sort_keys=True) + '\n')
    (out / 'bag_info.json').write_text(json.dumps(info, indent=2, sort_keys=True) + '\n')
    if plots:
        write_figures(log, out, title=f'({Path(bag).name})', waypoints_ned=wps,
                      rotor_band=(sc.vehicle.rotor.omega_min, sc.vehicle.rotor.omega_max),
                      rotors=info['plant'] != 'mavlink')
    return metrics
