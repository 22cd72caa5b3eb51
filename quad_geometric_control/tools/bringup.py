"""``qgc-bringup SCENARIO.yaml --out DIR``: the whole graph as separate processes.

Starts (in this order) the recorder, guidance, position_control, attitude_control,
mixer and the simulator, each its own process over DDS with the scenario as its
``--params-file``, supervises them and stops everything cleanly:

* the simulator exiting with status 0 is the end of the run (``duration`` reached): the
  other nodes get SIGINT, the recorder closes the bag, then the bag is analysed into
  ``DIR/metrics.json`` and the paper's figures;
* any other node exiting is reported with its status and the tail of its log; the run
  stops (or, with ``--respawn``, the node is started again after a backoff that doubles
  from 0.5 s to at most 8 s, at most ``--max-restarts`` times per node; then the run
  stops). A respawned recorder records into a new bag segment (``DIR/bag.1``,
  ``DIR/bag.2``...: a bag directory is never reused), the first segment is analysed; a
  respawned node uses Fast DDS's UDP transport only (:func:`respawn_env`);
* Ctrl-C / SIGTERM stops everything.

Exit status: 0 a complete run; the end node's status when it fails (the simulator's 3: the
vehicle diverged; the bridge's 2/3/4, ros/mavlink_bridge_node.py); 1 another node died (and
was not or no longer respawned); 2 a bad start (arguments, scenario, missing dependency);
3 timeout; 5 the run completed but its recording did not (a recorder that died, a bag
without its metadata, more than one segment, or a bag the analysis cannot use: the summary
line says which); 130 Ctrl-C.

With ``--plant mavlink`` the plant is a PX4 vehicle over MAVLink instead: guidance and
position_control feed the ``mavlink_bridge`` (PX4 runs the attitude and rate loops and the
mixer, so attitude_control and mixer are not started), every node on the wall clock
(``use_sim_time`` false: PX4 runs in real time), and the project's PX4-like test vehicle
(``qgc-vehicle``) is started too unless ``--external-vehicle`` (a real PX4 SITL on UDP
14540). The bridge ending its ``duration`` (the scenario's ``simulator.duration`` unless
``--duration``) is the end of the run; its setpoint-rate and latency figures go to
``DIR/bridge_stats.json``.

With ``--vehicles N`` (simulator plant) the graph is a fleet on one clock: in each
``<namespace>/uav1`` … ``/uavN`` the chain and a recorder (``DIR/uavK/bag``, analysed into
``DIR/uavK/``), vehicle k started and its plan moved (k − 1)·``--spacing`` east
(``trajectory.offset_ned``), and one simulator for all (``fleet.namespaces``) publishing
the domain's one ``/clock`` (``fleet_graph`` gives the same layout to
launch/fleet.launch.py). Fleet processes are named ``uavK/<node>``.

Logs go to ``DIR/logs/<node>.log`` (a fleet's: ``DIR/logs/uavK_<node>.log``). This is what ``ros2 launch`` does on a machine with a
full ROS 2 install (``launch/helix.launch.py``).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

NODE_MODULES = {
    'guidance': 'quad_geometric_control.ros.guidance_node',
    'position_control': 'quad_geometric_control.ros.position_control_node',
    'attitude_control': 'quad_geometric_control.ros.attitude_control_node',
    'mixer': 'quad_geometric_control.ros.mixer_node',
    'simulator': 'quad_geometric_control.ros.simulator_node',
    'recorder': 'quad_geometric_control.ros.recorder_node',
    'mavlink_bridge': 'quad_geometric_control.ros.mavlink_bridge_node',
    'control_chain': 'quad_geometric_control.ros.control_chain',   # composed mode
}
# the nodes the composed process (ros/control_chain.py) can hold, in chain order
CHAIN_NODES = ('guidance', 'position_control', 'attitude_control', 'mixer')
VEHICLE_MODULE = 'quad_geometric_control.sim.vehicle_endpoint'
STOP_GRACE_S = 10.0
POLL_S = 0.05
RESPAWN_BACKOFF_S = (0.5, 8.0)   # first wait before a respawn, the most it doubles to
MAX_RESTARTS = 5                 # per node (--max-restarts)
EXIT_RECORDING_INCOMPLETE = 5


@dataclass
class Proc:
    name: str
    cmd: list
    log_path: Path
    env: dict
    popen: subprocess.Popen | None = None
    restarts: int = 0
    #: the command of restart k (k = 1, 2, ...), if it differs from ``cmd``
    restart_cmd: object = None
    respawn_at: float | None = None     # monotonic time of a scheduled respawn
    _log: object = field(default=None, repr=False)

    def start(self) -> None:
        self._log = open(self.log_path, 'ab')
        self.popen = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                      env=self.env, start_new_session=True)

    def poll(self):
        return None if self.popen is None else self.popen.poll()

    def signal(self, sig) -> None:
        if self.popen is not None and self.popen.poll() is None:
            try:
                self.popen.send_signal(sig)
            except ProcessLookupError:
                pass

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors='replace').splitlines()
        except OSError:
            return ''
        return '\n'.join(lines[-n:])


def node_command(name: str, scenario: str, namespace: str, params: dict,
                 override_dir: Path | None = None, composed: list | None = None) -> list:
    """The command line of one node: ``python -m MODULE --ros-args --params-file ...``,
    or with ``composed`` (node names) of the composed chain, ``name`` =
    ``'control_chain'`` (``params`` then maps each node name to its overrides).

    ``params`` override the scenario. They go in a second parameter file under the key
    ``/**/<name>`` (written into ``override_dir``): ``-p name:=value`` would lose against
    the scenario's node-specific block, and a node-specific ``-p`` does not follow a
    namespace.
    """
    cmd = [sys.executable, '-m', NODE_MODULES[name]]
    if composed is not None:
        cmd += ['--nodes', ','.join(composed)]
    cmd += ['--ros-args', '--params-file', str(scenario)]
    by_node = {n: p for n, p in (params.items() if composed is not None
                                 else [(name, params)]) if p}
    if by_node:
        if override_dir is None:
            raise ValueError('override_dir is needed to pass parameters')
        path = write_override_file(Path(override_dir) / f'{name}{namespace.replace("/", "_")}'
                                   '.params.yaml', by_node)
        cmd += ['--params-file', str(path)]
    if namespace:
        cmd += ['-r', f'__ns:={namespace}']
    return cmd


def write_override_file(path: Path, params_by_node: dict) -> Path:
    """A ROS 2 parameter file holding, for each node name, its parameters under
    ``/**/<node name>`` (``core/param_yaml.py``: rcl reads back the same values and
    types)."""
    from ..core.param_yaml import dump_ros_params
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dump_ros_params({f'/**/{node_name}': params
                                     for node_name, params in params_by_node.items()}))
    return path


class Supervisor:
    """Start, watch and stop a set of node processes."""

    def __init__(self, procs: list[Proc], respawn: bool = False, log=print,
                 max_restarts: int = MAX_RESTARTS, backoff_s: tuple = RESPAWN_BACKOFF_S):
        self.procs = procs
        self.respawn = respawn
        self.max_restarts = max_restarts
        self.backoff_s = backoff_s
        self.log = log
        self._stop = False

    def request_stop(self, *_):
        self._stop = True

    def start_all(self, settle_s: float = 0.5) -> None:
        for p in self.procs:
            p.start()
            self.log(f'started {p.name} (pid {p.popen.pid})')
        time.sleep(settle_s)

    def run(self, end_node: str, timeout_s: float | None = None) -> int:
        """Supervise until ``end_node`` exits 0 (success), another node dies, Ctrl-C or
        timeout. Returns 0 on a complete run, the end node's status when it fails, 1 when
        another node dies, 3 on timeout, 130 on a stop request."""
        t0 = time.monotonic()
        status = 0
        while True:
            if self._stop:
                self.log('stop requested: shutting down')
                status = 130
                break
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                self.log(f'timeout after {timeout_s:.0f} s: shutting down')
                status = 3
                break
            now = time.monotonic()
            for p in self.procs:                     # respawns whose backoff is over
                if p.respawn_at is not None and now >= p.respawn_at:
                    p.respawn_at = None
                    p.restarts += 1
                    if p.restart_cmd is not None:
                        p.cmd = p.restart_cmd(p.restarts)
                    p.env = respawn_env(p.env)
                    p.start()
                    self.log(f'respawned {p.name} (pid {p.popen.pid}, restart {p.restarts} '
                             f'of at most {self.max_restarts}; DDS transport '
                             f'{p.env["FASTDDS_BUILTIN_TRANSPORTS"]})')
            dead = [(p, p.poll()) for p in self.procs
                    if p.poll() is not None and p.respawn_at is None]
            done = False
            for p, rc in dead:
                if p.name == end_node and rc == 0:
                    self.log(f'{p.name} finished the run')
                    done = True
                    continue
                self.log(f'node {p.name} died with status {rc}; its log ends:\n{p.tail()}')
                if self.respawn and p.name != end_node:
                    if p.restarts < self.max_restarts:
                        first, most = self.backoff_s
                        wait = min(first * 2.0 ** p.restarts, most)
                        p.respawn_at = now + wait
                        self.log(f'respawning {p.name} in {wait:.1f} s')
                        continue
                    self.log(f'{p.name} died {p.restarts + 1} times: no more respawns '
                             f'(--max-restarts {self.max_restarts})')
                # the end node's own status says how the run ended (simulator: 3 diverged;
                # bridge: 2 no link, 3 not completed, 4 end unconfirmed); another node: 1
                status = rc if p.name == end_node and rc > 0 else 1
            if done or status:
                break
            time.sleep(POLL_S)
        self.stop_all()
        return status

    def stop_all(self) -> None:
        # Stop upstream first and the recorders last, so the bags see the final messages.
        order = sorted(self.procs, key=lambda p: is_recorder(p.name))
        for p in order:
            p.signal(signal.SIGINT)
        self._wait([p for p in order if is_recorder(p.name)])
        self._wait(order)

    def _wait(self, procs) -> None:
        deadline = time.monotonic() + STOP_GRACE_S
        for p in procs:
            if p.popen is None:
                continue
            try:
                p.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.log(f'{p.name} did not stop in {STOP_GRACE_S:.0f} s: killing it')
                p.popen.kill()
                p.popen.wait()


def respawn_env(env: dict) -> dict:
    """The environment of a respawned node: Fast DDS's UDP transport only, unless the user
    chose the transports (``FASTDDS_BUILTIN_TRANSPORTS``). Fast DDS's shared-memory
    transport does not recover a port whose process was killed: the node started again
    matches its publishers and receives nothing (eProsima/Fast-DDS#5053, #5469; CI saw a
    respawned recorder match all ten topics and record nothing for 25 s). Over UDP on
    the loopback it receives as before; the other nodes keep shared memory among
    themselves. (Other RMWs ignore the variable.)"""
    env = dict(env)
    env.setdefault('FASTDDS_BUILTIN_TRANSPORTS', 'UDPv4')
    return env


def is_recorder(proc_name: str) -> bool:
    """``recorder``, or a fleet vehicle's ``uav1/recorder``."""
    return proc_name.rsplit('/', 1)[-1] == 'recorder'


def fleet_layout(namespace: str, vehicles: int, spacing: float, b0) -> list[tuple]:
    """[(namespace, b(0), plan offset)] of a bring-up: one vehicle in ``namespace``, or
    ``vehicles`` of them in ``<namespace>/uav1`` … ``/uavN``, vehicle i (from 0) started
    and its plan moved ``i * spacing`` east (NED y) of the scenario's."""
    if vehicles == 1:
        return [(namespace, None, None)]
    return [(f'{namespace}/uav{i + 1}', [float(b0[0]), float(b0[1]) + i * spacing, float(b0[2])],
             [0.0, i * spacing, 0.0]) for i in range(vehicles)]


def fleet_simulator_params(fleet: list[tuple], gate: dict) -> dict:
    """The one simulator's parameters for the vehicles of ``fleet`` (:func:`fleet_layout`):
    its ``fleet.*`` and the start gate ``gate`` (:func:`start_gate`), whose settle time grows
    with the vehicle count (more readers to find each other)."""
    return {**gate, 'start_settle_s': gate['start_settle_s'] * len(fleet),
            'fleet.namespaces': [ns.strip('/') for ns, _, _ in fleet],
            'fleet.initial_positions_ned': [x for _, b0, _ in fleet for x in b0]}


def fleet_graph(scenario: str, vehicles: int, spacing: float, bag_dir: str,
                record: bool = True, compose: bool = False, storage: str = 'mcap') -> list:
    """The nodes of a simulated fleet as data, for launch/fleet.launch.py: a list of
    (executable, namespace, parameter overrides) — in each ``/uavK`` the chain (or
    ``control_chain`` with ``compose``) with its plan moved (``trajectory.offset_ned``)
    and, with ``record``, a recorder into ``<bag_dir>/uavK``; then the one simulator
    (``fleet.namespaces``, ``fleet.initial_positions_ned``, the start gate of
    :func:`start_gate` in every namespace). The same layout as ``qgc-bringup --vehicles``
    (:func:`fleet_layout`)."""
    from ..core.params import load_scenario
    if vehicles < 2 or spacing <= 0.0:
        raise ValueError(f'a fleet needs at least 2 vehicles and a positive spacing, got '
                         f'{vehicles} and {spacing} (one vehicle: helix.launch.py)')
    sc = load_scenario(scenario)
    fleet = fleet_layout('', vehicles, spacing, sc.sim.b0)
    out = []
    for ns, _, offset in fleet:
        if record:
            out.append(('recorder', ns, {'output_dir': str(Path(bag_dir) / ns.strip('/')),
                                         'storage': storage, 'scenario_file': scenario}))
        chain = ['control_chain'] if compose else list(CHAIN_NODES)
        for exe in chain:
            out.append((exe, ns, {'trajectory.offset_ned': offset}
                        if exe in ('guidance', 'control_chain') else {}))
    gate = start_gate(record=record, compose=compose, ideal=sc.vehicle.actuators == 'ideal')
    out.append(('simulator', '', fleet_simulator_params(fleet, gate)))
    return out


def segment(bag_dir: Path, k: int) -> Path:
    """The bag directory of the recorder's k-th restart (k = 0: ``bag_dir`` itself)."""
    return bag_dir if k == 0 else bag_dir.with_name(f'{bag_dir.name}.{k}')


def recording_incomplete(bag_dir: Path, recorder: Proc) -> str | None:
    """Why the run's recording is not one complete bag, or None: the recorder restarted
    (its segments), or the bag was not closed (no metadata.yaml: the recorder died)."""
    parts = [segment(bag_dir, k) for k in range(recorder.restarts + 1)]
    if recorder.restarts:
        return (f'the recorder was restarted {recorder.restarts} time(s): the run is split '
                f'over {", ".join(str(p) for p in parts)}, with the gaps of its restarts')
    if not (bag_dir / 'metadata.yaml').exists():
        return (f'{bag_dir} was not closed by the recorder (no metadata.yaml; status '
                f'{recorder.poll()}): it holds what was flushed before the recorder stopped')
    return None


def start_gate(record: bool, compose: bool = False, extra_odom: int = 0,
               ideal: bool = False) -> dict:
    """The simulator's ``start_gate`` and ``start_settle_s`` for the sim-plant graph: it
    leaves t_0 only when every stage (and the recorder, if ``record``) subscribes to its
    inputs (odom: guidance, position_control, attitude_control; one reader of each other
    chain topic; composed: one odom reader for the process, the chain's own topics
    delivered inside it, ros/local_bus.py) and the simulator's own input (rotor_cmd, or
    wrench_cmd with ``ideal`` actuators, core/plant), then waits ``start_settle_s`` for
    the rest of the discovery. Used by bring-up and launch/helix.launch.py.

    The gate sees the recorder's subscriptions in the simulator's view of the graph; that
    the chain's writers have matched them is the discovery between the chain's and the
    recorder's participants, which the settle time waits for. Fast DDS announces a new
    participant in a burst and then every 3 s (its default announcement period): when
    the burst is missed, the pair finds each other up to 3 s later. Seen with the
    composed chain on a loaded 2-core machine: the recorder matched reference and
    attitude_target 3 s after the gate opened, and the 1 s run was over. So composed
    (one participant holds all the chain's writers) the settle is 4 s, one announcement
    period and a margin; with separate processes 1 s."""
    rec = 1 if record else 0
    sim_in = 1 if ideal else 0
    odom, inner = (1, 0) if compose else (3, 1)
    gate = (f'odom:{odom + rec + extra_odom},reference:{inner + rec},'
            f'attitude_target:{inner + rec},wrench_cmd:{inner + rec + sim_in},'
            f'rotor_cmd:{rec + 1 - sim_in}')
    return {'start_gate': gate, 'start_settle_s': (4.0 if compose else 1.0) if rec else 0.0}


def graph_env(domain_id: int | None = None) -> dict:
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def mavlink_bridge_params(args, sc, out: Path) -> dict:
    """The bridge's overrides for a bring-up: link, flight duration, stats file."""
    params = {'url': f'udpin:127.0.0.1:{args.mavlink_port}',
              # a flight: the plan on the vehicle's clock, the hover thrust estimated
              'odom_clock': 'vehicle', 'hover_thrust_estimate': True,
              'duration': float(args.duration if args.duration is not None else sc.sim.T),
              'stats_file': str((out / 'bridge_stats.json').resolve())}
    if args.bridge_mode:
        params['mode'] = args.bridge_mode
    if getattr(args, 'signing_key_file', None):   # both ends sign (MAVLink 2)
        params['signing_key_file'] = str(Path(args.signing_key_file).resolve())
    return params


def vehicle_command(port: int, sc, actuators: str = 'ideal',
                    signing_key_file: str | None = None) -> list:
    """The PX4-like test vehicle (sim/vehicle_endpoint.py) sending to our port, with
    the mass, air drag and thrust model (hover thrust and curve) the scenario gives the
    bridge (so that the bridge's normalised thrust means the same force to the vehicle).
    ``actuators``: ``'ideal'``
    (the vehicle's default: its PX4-like inner loop's wrench is applied exactly) or
    ``'scenario'`` (the scenario's ``vehicle.actuators``, rotor constants and limits, motor
    time constant and rate limit: the core mixer and rotor model inside the vehicle).
    ``signing_key_file``: the vehicle signs and accepts only signed messages with it."""
    bridge = sc.flat['mavlink_bridge']     # the schema's defaults and the scenario's block
    m, g = float(sc.vehicle.mass), float(sc.vehicle.g)
    hover = (float(bridge['hover_thrust']) if bridge['thrust_model'] == 'hover'
             else m * g / float(bridge['thrust_max_N']))
    cmd = [sys.executable, '-m', VEHICLE_MODULE, '--url', f'udpout:127.0.0.1:{port}',
           '--mass', repr(m), '--hover-thrust', repr(hover)]
    if bridge['thrust_curve'] != 'linear':
        w0, w1 = bridge['thrust_curve_omega']
        cmd += ['--thrust-curve', bridge['thrust_curve'],
                '--thrust-curve-k', repr(float(bridge['thrust_curve_k'])),
                '--thrust-curve-omega', repr(float(w0)), repr(float(w1))]
    if signing_key_file:
        cmd += ['--signing-key-file', str(Path(signing_key_file).resolve())]
    if sc.vehicle.linear_drag:   # the airframe's, whichever actuators fly it
        cmd += ['--linear-drag', repr(float(sc.vehicle.linear_drag))]
    if actuators == 'ideal':
        return cmd
    v, r = sc.vehicle, sc.vehicle.rotor
    return cmd + ['--actuators', v.actuators,
                  '--motor-time-constant', repr(float(v.motor_time_constant)),
                  '--rotor-accel-max', repr(float(v.rotor_accel_max)),
                  '--k-f', repr(float(r.k_f)), '--c-tauf', repr(float(r.c_tauf)),
                  '--arm-length', repr(float(r.D)), '--rotor-speed-min', repr(float(r.omega_min)),
                  '--rotor-speed-max', repr(float(r.omega_max))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='qgc-bringup', description=__doc__.splitlines()[0])
    ap.add_argument('scenario', help='scenario YAML (ROS 2 parameter file)')
    ap.add_argument('--out', required=True, help='output directory (bag/, logs/, metrics.json)')
    ap.add_argument('--plant', choices=('sim', 'mavlink'), default='sim')
    ap.add_argument('--namespace', default='', help='e.g. /uav1')
    ap.add_argument('--vehicles', type=int, default=1,
                    help='--plant sim: fly this many vehicles on one simulator and one /clock, '
                         'each with its own chain and recorder in <namespace>/uav1 .. /uavN '
                         '(DIR/uavK/), started and its plan moved --spacing apart (default 1)')
    ap.add_argument('--spacing', type=float, default=2.0,
                    help='--vehicles: distance between neighbouring vehicles, east [m] '
                         '(default 2)')
    ap.add_argument('--mode', choices=('lockstep', 'free_running'), default=None,
                    help='simulator mode (default: the scenario\'s)')
    ap.add_argument('--duration', type=float, default=None, help='override duration [s]')
    ap.add_argument('--no-record', action='store_true', help='do not record a bag')
    ap.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    ap.add_argument('--respawn', action='store_true', help='restart a node that dies')
    ap.add_argument('--max-restarts', type=int, default=MAX_RESTARTS,
                    help=f'--respawn: restarts per node at most (default {MAX_RESTARTS})')
    ap.add_argument('--compose', action='store_true',
                    help='run guidance, position_control, attitude_control and mixer as nodes '
                         'of one process on one executor (ros/control_chain.py), not four')
    ap.add_argument('--domain-id', type=int, default=None, help='ROS_DOMAIN_ID for the graph')
    ap.add_argument('--timeout', type=float, default=None, help='wall-clock limit [s]')
    ap.add_argument('--mavlink-port', type=int, default=14540,
                    help='--plant mavlink: UDP port of the offboard link on loopback '
                         '(default 14540, PX4 SITL\'s)')
    ap.add_argument('--external-vehicle', action='store_true',
                    help='--plant mavlink: do not start the test vehicle (fly a PX4 SITL)')
    ap.add_argument('--signing-key-file', default=None,
                    help='--plant mavlink: a file with the 32-byte MAVLink 2 signing key; the '
                         'bridge and the test vehicle sign with it and refuse what is not '
                         'signed with it')
    ap.add_argument('--vehicle-actuators', choices=('ideal', 'scenario'), default='ideal',
                    help="--plant mavlink: the test vehicle's actuators: ideal (its PX4-like "
                         "inner loop's wrench applied exactly; default) or the scenario's "
                         '(vehicle.actuators, rotor limits, motor lag: core/plant)')
    ap.add_argument('--bridge-mode', choices=('attitude', 'body_rates', 'position'),
                    default=None,
                    help="--plant mavlink: setpoint kind (default: the scenario's); "
                         "'position' hands the reference to PX4's own position controller "
                         '(the comparison, qgc-px4-compare)')
    ap.add_argument('--extra-odom-subscribers', type=int, default=0,
                    help='lockstep: also wait for this many more odom subscribers (e.g. a '
                         'tool of yours) before leaving t_0')
    args = ap.parse_args(argv)

    from ..configs import resolve_scenario
    from ..core.params import ParameterError, load_scenario
    args.scenario = str(resolve_scenario(args.scenario))
    try:
        sc = load_scenario(args.scenario)
    except ParameterError as exc:
        print(f'qgc-bringup: {exc}', file=sys.stderr)
        return 2
    if args.plant == 'mavlink' and args.mode is not None:
        print('qgc-bringup: --mode is the simulator\'s; with --plant mavlink the vehicle runs '
              'in real time', file=sys.stderr)
        return 2
    if args.vehicles < 1 or (args.vehicles > 1 and args.plant != 'sim'):
        print('qgc-bringup: --vehicles needs a positive count, and more than one vehicle the '
              'simulator plant (one PX4 per bring-up)', file=sys.stderr)
        return 2
    if args.vehicles > 1 and args.spacing <= 0.0:
        print('qgc-bringup: --spacing must be positive', file=sys.stderr)
        return 2
    out = Path(args.out)
    (out / 'logs').mkdir(parents=True, exist_ok=True)
    fleet = fleet_layout(args.namespace, args.vehicles, args.spacing, sc.sim.b0)
    bag_dirs = {ns: (out / ns.rsplit('/', 1)[-1] / 'bag' if args.vehicles > 1 else out / 'bag')
                for ns, _, _ in fleet}
    for bag_dir in bag_dirs.values():
        if not args.no_record and bag_dir.exists():
            print(f'qgc-bringup: {bag_dir} exists; choose another --out or remove it',
                  file=sys.stderr)
            return 2
    env = graph_env(args.domain_id)
    sim_params = {'stats_file': str((out / 'sim_stats.json').resolve())}
    if args.mode:
        sim_params['mode'] = args.mode
    if args.duration is not None:
        sim_params['duration'] = float(args.duration)
    # Leave t_0 only when every stage (and the recorder) subscribes to its inputs.
    sim_params.update(start_gate(record=not args.no_record, compose=args.compose,
                                 extra_odom=args.extra_odom_subscribers,
                                 ideal=sc.vehicle.actuators == 'ideal'))
    if args.vehicles > 1:    # one simulator flies them all and is the one /clock
        sim_params.update(fleet_simulator_params(fleet, sim_params))
    if args.plant == 'sim':
        names = ['guidance', 'position_control', 'attitude_control', 'mixer', 'simulator']
        end_node = 'simulator'
    else:
        names = ['guidance', 'position_control', 'mavlink_bridge']
        end_node = 'control_chain' if args.compose else 'mavlink_bridge'
    if not args.no_record:
        names.insert(0, 'recorder')
    from ..ros.entry import OPTIONAL, missing_dependency
    for n in names:
        message = missing_dependency(n) if n in OPTIONAL else None
        if message:
            print(f'qgc-bringup: {message}', file=sys.stderr)
            return 2
    procs = []
    recorders = {}     # namespace -> its recorder's Proc
    for ns, _, offset in fleet:
        # a fleet vehicle's processes are uavK/<node>; the simulator is the fleet's one
        prefix = f'{ns.rsplit("/", 1)[-1]}/' if args.vehicles > 1 else ''
        bag_dir = bag_dirs[ns]
        by_node = {}
        for n in names:
            params = {}
            if n == 'simulator':
                params = sim_params
            elif n == 'recorder':
                params = {'output_dir': str(bag_dir.resolve()), 'storage': args.storage,
                          'scenario_file': str(Path(args.scenario).resolve())}  # in the bag
            if args.plant == 'mavlink':
                params['use_sim_time'] = False     # no /clock: PX4 runs in real time
                if n == 'guidance':      # take off from where the vehicle is, join the plan
                    params['trajectory.start'] = 'takeoff'
            if n == 'guidance' and offset is not None:
                params['trajectory.offset_ned'] = offset
            if n == 'mavlink_bridge':
                params.update(mavlink_bridge_params(args, sc, out))
            by_node[n] = params
        # composed: the chain's stages, and with a MAVLink plant the bridge, in one process
        chain = ([n for n in names if n in CHAIN_NODES or n == 'mavlink_bridge']
                 if args.compose else [])
        for n in names:
            if n == 'simulator' and any(p.name == 'simulator' for p in procs):
                continue    # a fleet's one simulator
            node_ns = '' if (n == 'simulator' and args.vehicles > 1) else ns
            if n in chain:
                if n != chain[0]:
                    continue
                n, cmd = 'control_chain', node_command(
                    'control_chain', args.scenario, node_ns, {c: by_node[c] for c in chain},
                    override_dir=out / 'params', composed=chain)
            else:
                cmd = node_command(n, args.scenario, node_ns, by_node[n],
                                   override_dir=out / 'params')
            name = n if n == 'simulator' else prefix + n
            procs.append(Proc(name, cmd, out / 'logs' / f'{name.replace("/", "_")}.log', env))
            if n == 'recorder':      # a respawned recorder records into a new segment
                recorders[ns] = procs[-1]
                procs[-1].restart_cmd = (
                    lambda k, ns=ns, bag_dir=bag_dir, rec=by_node['recorder']: node_command(
                        'recorder', args.scenario, ns,
                        dict(rec, output_dir=str(segment(bag_dir, k).resolve())),
                        override_dir=out / 'params'))
    # the simulator last: it leaves t_0 once the stages are up (its start gate)
    procs.sort(key=lambda p: p.name == 'simulator')
    if args.plant == 'mavlink' and not args.external_vehicle:
        procs.append(Proc('vehicle', vehicle_command(args.mavlink_port, sc,
                                                     args.vehicle_actuators,
                                                     args.signing_key_file),
                          out / 'logs' / 'vehicle.log', env))

    if args.plant == 'mavlink':
        print(f'[qgc-bringup] MAVLink plant on udp 127.0.0.1:{args.mavlink_port}'
              + (' (external vehicle)' if args.external_vehicle else ' (test vehicle)'),
              flush=True)
    sup = Supervisor(procs, respawn=args.respawn, max_restarts=args.max_restarts,
                     log=lambda m: print(f'[qgc-bringup] {m}', flush=True))
    signal.signal(signal.SIGINT, sup.request_stop)
    signal.signal(signal.SIGTERM, sup.request_stop)
    sup.start_all()
    status = sup.run(end_node, timeout_s=args.timeout)
    for who, stats_path in (('simulator', out / 'sim_stats.json'),
                            ('mavlink_bridge', out / 'bridge_stats.json')):
        if stats_path.exists():
            print(f'[qgc-bringup] {who}: {stats_path.read_text().strip()}')
    incomplete = [] if args.no_record else [
        why for ns, rec in recorders.items()
        if (why := recording_incomplete(bag_dirs[ns], rec)) is not None]
    for why in incomplete:
        print(f'[qgc-bringup] recording incomplete: {why}', flush=True)
    if status != 0:
        print(f'[qgc-bringup] run did not complete (status {status}); logs in {out / "logs"}')
        return status
    done = EXIT_RECORDING_INCOMPLETE if incomplete else 0
    if not args.no_record:
        try:
            from .bag_analysis import AnalysisError, analyze_bag
        except ImportError as exc:  # analysis not available
            print(f'[qgc-bringup] bag written to {bag_dir}; analysis unavailable: {exc}')
            return done
        if args.plant == 'mavlink':
            # no wrench_cmd/rotor_cmd (PX4 mixes): the figures and metrics of the
            # simulator plant do not apply; the bag holds odom, reference, attitude_target
            print(f'[qgc-bringup] bag: {bag_dir}')
            return done
        for ns, bag_dir in bag_dirs.items():
            where = bag_dir.parent
            try:
                metrics = analyze_bag(bag_dir, where, scenario=args.scenario, namespace=ns)
            except AnalysisError as exc:   # e.g. a topic the recorder never received
                print(f'[qgc-bringup] bag: {bag_dir}; not analysed: {exc}', flush=True)
                done = EXIT_RECORDING_INCOMPLETE
                continue
            print(json.dumps({k: metrics.get(k) for k in (
                'final_position_error_m', 'max_thrust_N', 'max_torque_Nm')}))
            print(f'[qgc-bringup] bag: {bag_dir}\n[qgc-bringup] metrics: '
                  f'{where / "metrics.json"}\n[qgc-bringup] figures: {where}/*.png')
        if incomplete:
            print(f'[qgc-bringup] the metrics cover only what the first segment holds; '
                  f'exiting with status {done}')
    return done


if __name__ == '__main__':
    sys.exit(main())
