"""core/failsafe.py's divergence check (the simulator's envelope), without ROS."""
from __future__ import annotations

import numpy as np
import pytest

from quad_geometric_control.core.failsafe import plant_divergence
from quad_geometric_control.core.so3 import exp_so3
from quad_geometric_control.core.types import RigidBodyState

LIMITS = (1000.0, 100.0, 50.0)     # m, m/s, rad/s: the schema's defaults


def _state(b=(1.0, 2.0, -3.0), v=(0.5, 0.0, 0.1), w=(0.1, -0.2, 0.3)):
    return RigidBodyState(R=exp_so3([0.2, -0.1, 0.3]), b=np.array(b, float),
                          v=np.array(v, float), Omega=np.array(w, float), t=1.0)


def test_inside_the_envelope_is_no_divergence():
    assert plant_divergence(_state(), *LIMITS) is None
    # on the bounds themselves: still inside (the check is "beyond")
    assert plant_divergence(_state(b=(1000.0, 0, 0), v=(0, 100.0, 0), w=(0, 0, 50.0)),
                            *LIMITS) is None


@pytest.mark.parametrize('state, reason', [
    (_state(b=(600.0, 0.0, -800.1)), 'the vehicle is 1000 m from the origin, beyond '
                                     'divergence.max_distance = 1000'),
    (_state(v=(0.0, -100.5, 0.0)), 'the vehicle moves at 100.5 m/s, beyond '
                                   'divergence.max_speed = 100'),
    (_state(w=(30.0, 40.0, 1.0)), 'the vehicle turns at 50.01 rad/s, beyond '
                                  'divergence.max_rate = 50'),
    (_state(w=(0.0, np.nan, 0.0)), 'the state is not finite'),
    (_state(b=(np.inf, 0.0, 0.0)), 'the state is not finite'),
])
def test_each_bound_names_itself(state, reason):
    assert plant_divergence(state, *LIMITS) == reason
