"""Thrust curves, the thrust model built on them, and the online hover-thrust estimator."""
import math

import numpy as np
import pytest

from quad_geometric_control.core.thrust import (LINEAR, HoverThrustConfig, HoverThrustEstimator,
                                                ThrustCurve)
from quad_geometric_control.mavlink.setpoints import ThrustModel

G = 9.81
GZ_X500 = ThrustCurve.rotor_speed(150.0, 1000.0)      # omega = 150 + 850 u rad/s, f ∝ omega²
CURVES = [LINEAR, ThrustCurve.quadratic(0.0), ThrustCurve.quadratic(0.35),
          ThrustCurve.quadratic(1.0), GZ_X500]


@pytest.mark.parametrize('curve', CURVES, ids=lambda c: f'{c.kind}-{c.k}-{c.omega_min}')
def test_curve_is_increasing_ends_at_one_and_inverts(curve):
    u = np.linspace(0.0, 1.0, 1001)
    c = np.array([curve.c(x) for x in u])
    assert c[-1] == pytest.approx(1.0, abs=1e-15) and np.all(np.diff(c) > 0)
    back = np.array([curve.inverse(x) for x in c])
    np.testing.assert_allclose(back, u, atol=1e-12)
    # the derivative against a central difference (error O(h²) of c''' = 0: exact to round-off)
    h = 1e-6
    for x in (0.1, 0.5, 0.9):
        assert curve.dc(x) == pytest.approx((curve.c(x + h) - curve.c(x - h)) / (2 * h), rel=1e-7)


def test_gz_x500_curve_values():
    # omega = 150 + 850 u: c(u) = ((150 + 850 u) / 1000)²; its hover at u = 0.60 needs
    # c = 0.66² = 0.4356 of full thrust (a linear model calibrated at 0.5 would command 0.5
    # of the force instead of 0.4356 at u = 0.5: 15 % off)
    assert GZ_X500.c(0.0) == pytest.approx(0.0225)
    assert GZ_X500.c(0.6) == pytest.approx(0.4356)
    assert GZ_X500.inverse(0.4356) == pytest.approx(0.6)


@pytest.mark.parametrize('curve', CURVES, ids=lambda c: f'{c.kind}-{c.k}-{c.omega_min}')
def test_hover_calibrated_model_holds_the_weight_at_hover_thrust(curve):
    m = 2.0
    tm = ThrustModel.from_hover_thrust(0.6, m, G, curve)
    assert tm.force(0.6) == pytest.approx(m * G, rel=1e-12)
    nt = tm.normalise(m * G)
    assert nt.value == pytest.approx(0.6, abs=1e-12) and not nt.saturated
    for u in (0.2, 0.45, 0.8):
        assert tm.normalise(tm.force(u)).value == pytest.approx(u, abs=1e-12)
    assert tm.normalise(2 * tm.f_max) == (1.0, True)
    assert tm.normalise(-1.0) == (0.0, True)
    re = tm.with_hover_thrust(0.5, m, G)
    assert re.curve == curve and re.force(0.5) == pytest.approx(m * G)


def test_curve_validation():
    with pytest.raises(ValueError, match='kind'):
        ThrustCurve('cubic')
    with pytest.raises(ValueError, match='THR_MDL_FAC'):
        ThrustCurve.quadratic(1.5)
    with pytest.raises(ValueError, match='omega_min < omega_max'):
        ThrustCurve.rotor_speed(1000.0, 150.0)
    with pytest.raises(ValueError, match='hover_thrust'):
        HoverThrustEstimator(1.2)


def fly_vertical(curve, u_true, u_guess, seconds=20.0, dt=0.02, noise=1.0, seed=3,
                 step_at=None, u_after=None, estimate=True):
    """1-D hover: a_up = g c(u)/c(u_true) − g + noise; the command comes from a PD on the
    altitude error through the *estimated* hover thrust (as the bridge does), so a wrong
    estimate is an altitude offset: e = g (1 − c(û)/c(u_h)) / kp at rest."""
    rng = np.random.default_rng(seed)
    est = HoverThrustEstimator(u_guess, G, curve)
    kp, kd = 8.76, 5.76                  # the position loop per unit mass (P/m, L_v/m)
    z, v, t = 0.0, 0.0, 0.0
    zs = []
    while t < seconds:
        if step_at is not None and t >= step_at:
            u_true = u_after
        a_cmd = -kp * z - kd * v
        u = curve.inverse((a_cmd + G) * curve.c(est.hover_thrust) / G)
        a = G * curve.c(u) / curve.c(u_true) - G
        v += a * dt
        z += v * dt
        t += dt
        if estimate:
            est.update(dt, a + noise * rng.standard_normal(), u, 1.0)
        zs.append(z)
    return est, np.array(zs)


@pytest.mark.parametrize('curve,u_true', [(LINEAR, 0.4905), (GZ_X500, 0.60),
                                          (ThrustCurve.quadratic(0.35), 0.55)],
                         ids=['sih', 'gz_x500', 'thr_mdl_fac'])
def test_estimator_removes_the_hover_offset(curve, u_true):
    # starting from MPC_THR_HOVER's default 0.5 (gz_x500: 17 % of force off at hover)
    est, z = fly_vertical(curve, u_true, 0.5)
    # noise 1 m/s² per 50 Hz sample, H ≈ g/u_h ≈ 20 per unit of u_h: one sample pins u_h
    # to ~0.05; the filter (process noise 0.0036/s) averages ~100 samples → ~0.005
    assert est.hover_thrust == pytest.approx(u_true, abs=0.01)
    # altitude offset of the last 5 s: |e| = g |1 − c(û)/c(u_h)| / kp ≤ 2 cm needs the
    # thrust fraction within 1.8 % of the truth
    assert np.max(np.abs(z[-250:])) < 0.02
    _, z_fixed = fly_vertical(curve, u_true, 0.5, estimate=False)
    if abs(curve.c(0.5) / curve.c(u_true) - 1.0) > 0.05:
        assert np.mean(np.abs(z_fixed[-250:])) > 0.05     # without it: a standing offset


def test_estimator_follows_a_payload_change():
    est, z = fly_vertical(LINEAR, 0.45, 0.45, seconds=40.0, step_at=10.0, u_after=0.55)
    assert est.hover_thrust == pytest.approx(0.55, abs=0.01)
    assert np.max(np.abs(z[-250:])) < 0.02


def test_estimator_clamps_to_its_range_and_ignores_nan():
    est = HoverThrustEstimator(0.5, G, config=HoverThrustConfig(thrust_range=0.1))
    assert not est.update(0.02, math.nan, 0.5, 1.0)
    for _ in range(2000):                       # a vehicle far heavier than the range allows
        est.update(0.02, -3.0, 0.5, 1.0)
    assert est.hover_thrust == pytest.approx(0.6)
