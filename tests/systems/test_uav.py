"""UAV against an independent quadrotor model (rotorpy) and hand-derived cases."""

import copy

import numpy as np
import pytest
import torch
from rotorpy.vehicles.crazyflie_params import quad_params as CRAZYFLIE
from rotorpy.vehicles.multirotor import Multirotor, quat_dot
from scipy.spatial.transform import Rotation

import systems
from systems import uav as uav_module
from tests.helpers import random_inputs, random_states

uav = systems.get("uav")
K_ETA = 2.3e-8  # any thrust coefficient: rotorpy works in rotor speeds, f = k_eta w^2


def _rotorpy_vehicle(xi):
    m, I_xx, I_yy, I_zz = (float(v) for v in xi)
    p = copy.deepcopy(CRAZYFLIE)
    p.update(mass=m, Ixx=I_xx, Iyy=I_yy, Izz=I_zz, Ixy=0.0, Ixz=0.0, Iyz=0.0, k_eta=K_ETA, k_m=uav_module.K_TAU * K_ETA)
    p["rotor_pos"] = {f"r{i + 1}": np.array([x, y, 0.0]) for i, (x, y) in enumerate(uav_module.ROTOR_XY)}
    p["rotor_directions"] = np.array(uav_module.ROTOR_DIRECTIONS)
    return Multirotor(p, aero=False)


def _quat(eta):
    phi, theta, psi = eta
    return Rotation.from_euler("ZYX", [psi, theta, phi]).as_quat()  # [i, j, k, w]


def test_matches_rotorpy_rigid_body():
    """v_dot and omega_dot equal rotorpy's (drag off) at the same attitude, velocity, rates and
    rotor thrusts; our Euler-angle rates map to rotorpy's quaternion derivative."""
    gen = torch.Generator().manual_seed(21)
    n = 40
    x = random_states(uav, n, gen)
    u = random_inputs(uav, n, gen)
    xi = torch.cat([uav.params.sample(n - 1, gen), uav.params.ood["x1.5"][None]])
    ours = uav.f(x, u, xi).numpy()
    for i in range(n):
        xs, us = x[i].numpy(), u[i].numpy()
        vehicle = _rotorpy_vehicle(xi[i])
        state = {"x": xs[0:3], "v": xs[6:9], "q": _quat(xs[3:6]), "w": xs[9:12], "wind": np.zeros(3),
                 "rotor_speeds": np.sqrt(us / K_ETA)}
        sdot = vehicle._s_dot_fn(0.0, Multirotor._pack_state(state), state["rotor_speeds"])
        np.testing.assert_allclose(ours[i, 0:3], sdot[0:3], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ours[i, 6:9], sdot[3:6], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ours[i, 9:12], sdot[10:13], rtol=1e-9, atol=1e-7)
        # attitude kinematics: q(eta + h eta_dot) - q(eta - h eta_dot) over 2h vs rotorpy's q_dot
        h = 1e-6
        dq = (_quat(xs[3:6] + h * ours[i, 3:6]) - _quat(xs[3:6] - h * ours[i, 3:6])) / (2 * h)
        np.testing.assert_allclose(dq, quat_dot(state["q"], xs[9:12]), atol=1e-7)


def test_hover_is_an_equilibrium_within_the_thrust_limit():
    for xi in (uav.params.nominal, uav.params.low, uav.params.high, uav.params.ood["x1.5"]):
        f = uav.u_eq(xi)
        assert float(f.sum()) == float(xi[0]) * uav_module.G
        assert bool((f < uav.u_high).all())
        assert uav.f(uav.x_eq, f, xi).abs().max().item() < 1e-15


def test_pure_yaw_torque():
    """Adding +d, -d, +d, -d to hover thrusts keeps T and roll/pitch torque and gives
    r_dot = 4 d k_tau / I_zz, nothing else."""
    xi = uav.params.nominal
    d = 0.01
    u = uav.u_eq(xi) + torch.tensor([d, -d, d, -d], dtype=torch.float64)
    f = uav.f(uav.x_eq, u, xi)
    expected = torch.zeros(12, dtype=torch.float64)
    expected[11] = 4 * d * uav_module.K_TAU / float(xi[3])
    torch.testing.assert_close(f, expected, rtol=1e-12, atol=1e-12)


def test_free_fall_and_tilted_thrust():
    """No thrust: v_dot = -g e3 at any attitude. Hover thrust rolled by phi: the thrust leans to -y."""
    gen = torch.Generator().manual_seed(22)
    x = random_states(uav, 10, gen)
    x[:, 9:] = 0.0
    f = uav.f(x, torch.zeros(10, 4, dtype=torch.float64), uav.params.nominal)
    torch.testing.assert_close(f[:, 6:9], torch.tensor([0.0, 0.0, -uav_module.G], dtype=torch.float64).expand(10, 3))
    torch.testing.assert_close(f[:, 9:], torch.zeros(10, 3, dtype=torch.float64))
    phi = 0.3
    x1 = torch.zeros(12, dtype=torch.float64)
    x1[3] = phi
    f1 = uav.f(x1, uav.u_eq(), uav.params.nominal)
    g = uav_module.G
    torch.testing.assert_close(f1[6:9], torch.tensor([0.0, -g * np.sin(phi), g * (np.cos(phi) - 1)], dtype=torch.float64))


def test_gyroscopic_coupling():
    """Torque-free spin about two axes couples through (I_yy - I_zz) q r / I_xx etc."""
    xi = uav.params.nominal
    x = torch.zeros(12, dtype=torch.float64)
    x[10], x[11] = 1.5, -2.0  # q, r
    f = uav.f(x, uav.u_eq(xi), xi)
    I_xx, I_yy, I_zz = (float(v) for v in xi[1:])
    assert f[9].item() == pytest.approx((I_yy - I_zz) * 1.5 * -2.0 / I_xx, rel=1e-14)
    assert f[10].item() == 0.0 and f[11].item() == 0.0
