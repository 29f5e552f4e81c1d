"""Car error dynamics against CommonRoad's own single-track model (vehiclemodels)."""

import copy
import math

import numpy as np
import pytest
import torch
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
from vehiclemodels.utils.acceleration_constraints import acceleration_constraints
from vehiclemodels.utils.steering_constraints import steering_constraints
from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

import systems
from systems import car as car_module
from tests.helpers import random_inputs, random_states

car = systems.get("car")
_VEHICLE_2 = parameters_vehicle2()


def _commonroad_params(xi):
    """vehiclemodels parameters for xi, with C_S = -p_ky1/p_dy1 kept at its nominal value."""
    a, b, m, I_z, p_dy1 = (float(v) for v in xi)
    p = copy.deepcopy(_VEHICLE_2)
    p.a, p.b, p.m, p.I_z = a, b, m, I_z
    p.tire.p_dy1 = p_dy1
    p.tire.p_ky1 = -car_module.C_S * p_dy1
    return p


def _error_rate_from_commonroad(x_err, u, xi, t, heading, origin):
    """Map an error state to the global ST state for a reference point moving at v_ref along a
    straight path (given heading and start), call vehicle_dynamics_st, and map the derivative back."""
    s_xe, s_ye, delta, v_e, psi_e, psi_e_dot, beta = x_err
    c, s = math.cos(heading), math.sin(heading)
    ref = origin + car_module.V_REF * t * np.array([c, s])
    pos = ref + np.array([c * s_xe - s * s_ye, s * s_xe + c * s_ye])
    x_glob = [pos[0], pos[1], delta, car_module.V_REF + v_e, heading + psi_e, psi_e_dot, beta]
    d = vehicle_dynamics_st(x_glob, list(u), _commonroad_params(xi))
    # d/dt of the path-frame error: rotate the velocity relative to the moving reference point
    rel = np.array([d[0], d[1]]) - car_module.V_REF * np.array([c, s])
    return np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], d[2], d[3], d[4], d[5], d[6]])


def test_matches_commonroad_single_track_in_error_coordinates():
    gen = torch.Generator().manual_seed(11)
    rng = np.random.default_rng(11)
    n = 300
    x = random_states(car, n, gen)
    u = random_inputs(car, n, gen)
    xi = torch.cat([car.params.sample(n - 2, gen), torch.stack(list(car.params.ood.values()))])
    ours = car.f(x, u, xi).numpy()
    for i in range(n):
        theirs = _error_rate_from_commonroad(
            x[i].numpy(), u[i].numpy(), xi[i].numpy(), t=rng.uniform(0, 20), heading=rng.uniform(-math.pi, math.pi),
            origin=rng.uniform(-50, 50, 2),
        )
        np.testing.assert_allclose(ours[i], theirs, rtol=1e-9, atol=1e-9)


def test_commonroad_input_constraints_are_inactive_in_the_box():
    """Our f omits CommonRoad's steering and acceleration constraints; that is exact only if they
    pass every admissible input through unchanged on the state box (checked at its extremes too)."""
    p = parameters_vehicle2()
    lo, hi = car.box
    v_ref = car_module.V_REF
    for delta in (float(lo[2]), 0.0, float(hi[2])):
        for v_delta in np.linspace(float(car.u_low[0]), float(car.u_high[0]), 9):
            assert steering_constraints(delta, v_delta, p.steering) == v_delta
    for v in (v_ref + float(lo[3]), v_ref, v_ref + float(hi[3])):
        assert v > 0.1  # CommonRoad's dynamic (not kinematic) branch
        for a_x in np.linspace(float(car.u_low[1]), float(car.u_high[1]), 9):
            assert acceleration_constraints(v, a_x, p.longitudinal) == a_x


def test_parameters_come_from_commonroad_vehicle_2():
    p = parameters_vehicle2()
    nominal = dict(zip(car.params.names, car.params.nominal.tolist()))
    assert nominal == {"a": p.a, "b": p.b, "m": p.m, "I_z": p.I_z, "p_dy1": p.tire.p_dy1}
    assert car_module.C_S == pytest.approx(21.92 / 1.0489, rel=1e-12)
    torch.testing.assert_close(car.params.low, 0.5 * car.params.nominal)
    torch.testing.assert_close(car.params.high, 1.5 * car.params.nominal)


def test_p_dy1_would_cancel_in_commonroad_but_not_here():
    """In CommonRoad's own parametrisation (p_ky1 fixed) p_dy1 cancels; our mu = p_dy1 does not."""
    x = [0.0, 0.0, 0.1, 11.0, 0.0, 0.3, 0.05]
    u = [0.1, 1.0]
    p1, p2 = parameters_vehicle2(), parameters_vehicle2()
    p2.tire.p_dy1 *= 1.3
    d1, d2 = np.array(vehicle_dynamics_st(x, u, p1)), np.array(vehicle_dynamics_st(x, u, p2))
    np.testing.assert_allclose(d1, d2, rtol=1e-12)
    xe = torch.tensor([0.0, 0.0, 0.1, 1.0, 0.0, 0.3, 0.05], dtype=torch.float64)
    f1 = car.f(xe, torch.tensor(u, dtype=torch.float64), car.xi())
    f2 = car.f(xe, torch.tensor(u, dtype=torch.float64), car.xi(p_dy1=1.3 * 1.0489))
    assert (f1 - f2)[5:].abs().min().item() > 1e-3


def test_mass_cancels_from_slip_rate():
    """beta' does not depend on m (as in CommonRoad); psi_e_dot' does."""
    gen = torch.Generator().manual_seed(12)
    x, u = random_states(car, 16, gen), random_inputs(car, 16, gen)
    f1, f2 = car.f(x, u, car.xi()), car.f(x, u, car.xi(m=700.0))
    torch.testing.assert_close(f1[:, 6], f2[:, 6], rtol=1e-13, atol=1e-13)
    assert (f1[:, 5] - f2[:, 5]).abs().max().item() > 1e-3
