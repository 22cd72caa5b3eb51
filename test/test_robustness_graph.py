"""The simulator node applies the same disturbances, model error and odometry noise/delay as
the offline loop: a disturbed paper helix through the graph equals the offline run."""
from __future__ import annotations

import numpy as np
import pytest

from graph_util import CONFIG, Graph, fresh_domain_id, seen_tail
from quad_geometric_control.core.plant import disturbances as dist
from quad_geometric_control.core.closed_loop import run_closed_loop
from quad_geometric_control.core.params import read_param_file, validated_groups
from quad_geometric_control.core.types import RigidBodyState
from quad_geometric_control.tools.experiments.robustness_report import case_scenario
from test_graph import Probe

pytestmark = pytest.mark.slow   # a long graph run

DISTURBED = {
    'disturbance.wind_force_ned': [2.0, -1.0, 0.5],
    'disturbance.gust_std_ned': [1.0, 1.0, 0.5],
    'disturbance.torque_frd': [0.01, -0.01, 0.002],
    'disturbance.seed': 5.0,
    'model_error.mass_scale': 1.1,
    'model_error.inertia_scale': [0.9, 1.1, 1.0],
    'odom_noise.position_std': 0.001,
    'odom_noise.velocity_std': 0.005,
    'odom_noise.attitude_std': 0.001,
    'odom_noise.rate_std': 0.005,
    'odom_noise.delay_steps': 1.0,
}

# subscribers per topic: the stages (the simulator reads wrench_cmd: the paper's helix has
# ideal actuators), plus the probe on odom and reference
GATE = 'odom:4,reference:2,attitude_target:1,wrench_cmd:2'


def test_disturbed_helix_graph_equals_offline(tmp_path):
    domain = fresh_domain_id()
    duration = 1.0
    scen = CONFIG / 'paper_helix.yaml'
    groups = validated_groups(read_param_file(scen))
    sc = case_scenario(groups, {**DISTURBED, 'duration': duration})
    assert sc.vehicle.actuators == 'ideal'
    log, _ = run_closed_loop(sc)
    N = sc.sim.steps
    # what odom carries: the offline true states through the same measurement model
    world = dist.SimulatedWorld.from_config(dist.config_from_flat(sc.flat['simulator']))
    meas = np.array([world.measure(RigidBodyState(R=log['R'][k], b=log['b'][k], v=log['v'][k],
                                                  Omega=log['Omega'][k], t=log['t'][k])).b
                     for k in range(N + 1)])
    probe = Probe(domain)
    g = Graph(domain, scen, tmp_path)
    try:
        g.start_controllers()
        probe.wait_matched()
        # leave t_0 only once every stage and the probe subscribe (discovery under load)
        g.start('simulator', 'simulator_node', duration=duration, start_gate=GATE,
                start_settle_s=1.0, **DISTURBED)
        ok = probe.spin_until(lambda: N * 10_000_000 in probe.odom, 120.0)
        assert ok, f'only {len(probe.odom)} of {N + 1} steps; sim log:\n' + g.log('simulator')
    finally:
        g.close()
        probe.close()
    stamps = sorted(probe.odom)
    idx = seen_tail(stamps, 10_000_000, last_ns=N * 10_000_000)
    b_graph = np.array([probe.odom[s].b for s in stamps])
    err = np.max(np.linalg.norm(b_graph - meas[idx], axis=1))
    assert err < 1e-6, f'graph and offline differ by {err:.3e} m'
    # and the disturbances were really on: the measured odom is not the true state
    assert np.max(np.linalg.norm(meas - log['b'], axis=1)) > 1e-3
