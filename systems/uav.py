"""Crazyflie 2 nano-quadrotor, 3D stabilisation to hover at the origin.

x = (p, eta, v, omega): position p and velocity v in the world frame (z up), ZYX Euler angles
eta = (phi, theta, psi) (R = Rz(psi) Ry(theta) Rx(phi)), body rates omega = (p, q, r).
u = the four rotor thrusts f_1..f_4 (N), mixed into the total thrust and body torques

    T = sum f_i,   tau = sum r_i x (0, 0, f_i) + k_tau sum s_i f_i e3,

for rotors at r_i in an X layout with arm ARM and spin directions s_i. xi = (m, I_xx, I_yy, I_zz).

    p_dot     = v
    v_dot     = -g e3 + R(eta) e3 T / m
    eta_dot   = W(eta) omega
    J omega_dot = tau - omega x J omega,  J = diag(I_xx, I_yy, I_zz)

Numbers: m and J from Forster (2015), arm 0.046 m, up to 0.16 N per rotor, torque-to-thrust ratio
k_tau = C_D / C_T = 7.9379e-12 / 3.1582e-10 m (Forster's rotor constants). Hover (x = 0,
f_i = m g / 4) is the equilibrium.
"""

from __future__ import annotations

import math

import torch

from systems._base import ParamSpace, System, as_vector

G = 9.81
ARM = 0.046
F_MAX = 0.16
K_TAU = 7.9379e-12 / 3.1582e-10
_H = ARM / math.sqrt(2.0)
#: Rotor positions (x, y) in the body frame and spin directions, X layout.
ROTOR_XY = ((_H, _H), (_H, -_H), (-_H, -_H), (-_H, _H))
ROTOR_DIRECTIONS = (1.0, -1.0, 1.0, -1.0)
#: Bryson-rule R factor of the LQR baseline: keeps the closed loop slow enough for dt = 0.01 s
#: (README, Protocol: the Crazyflie's rate loop is fast).
LQR_R = 5.0
#: Departures from train.settings' defaults: the control-affine D and pi_lr = 2e-4, as for the car
#: (the 12 states leave the generic D too few samples to get the action dependence right), and the
#: safeguarded policy step with a 1 s horizon (pi_check_steps = 100, about half the LQR settle
#: time). D-learning on the UAV at 1.5x from the LQR-regressed policy (seed 0) went from 100%
#: success to 0% at iteration 5 without it (the learned V is flat in the body rates, so L_pi
#: destabilised the fast rate loop unseen: closed-loop eigenvalue 2.4 +- 32.8j), and stayed at
#: 100% with it through 13 iterations (settle 131 -> 121 steps, later steps mostly dropped).
TRAIN_DEFAULTS = {"nets": {"d_form": "affine"}, "dlearning": {"pi_lr": 2e-4, "pi_check_steps": 100}}
#: State pairs drawn as 2-D slices in reports (others held at 0).
REPORT_SLICES = ((0, 4), (1, 3), (2, 8), (5, 11))


def mixer(f):
    """(T, tau_x, tau_y, tau_z) from the rotor thrusts f = (f_1, .., f_4): tau = sum r_i x f_i e3 + yaw drag."""
    T = f[0] + f[1] + f[2] + f[3]
    tau_x = sum(y * fi for (_, y), fi in zip(ROTOR_XY, f))
    tau_y = sum(-x * fi for (x, _), fi in zip(ROTOR_XY, f))
    tau_z = sum(K_TAU * s * fi for s, fi in zip(ROTOR_DIRECTIONS, f))
    return T, tau_x, tau_y, tau_z


def dynamics(x, u, xi, ops):
    """f(x, u; xi) of the rigid-body quadrotor (module docstring)."""
    _px, _py, _pz, phi, theta, psi, vx, vy, vz, p, q, r = x
    m, I_xx, I_yy, I_zz = xi
    T, tau_x, tau_y, tau_z = mixer(u)
    s_phi, c_phi = ops.sin(phi), ops.cos(phi)
    s_th, c_th, t_th = ops.sin(theta), ops.cos(theta), ops.tan(theta)
    s_psi, c_psi = ops.sin(psi), ops.cos(psi)
    a = T / m
    return [
        vx,
        vy,
        vz,
        # eta_dot = W(eta) omega for ZYX Euler angles
        p + s_phi * t_th * q + c_phi * t_th * r,
        c_phi * q - s_phi * r,
        (s_phi * q + c_phi * r) / c_th,
        # R e3 T / m - g e3
        (c_psi * s_th * c_phi + s_psi * s_phi) * a,
        (s_psi * s_th * c_phi - c_psi * s_phi) * a,
        c_th * c_phi * a - G,
        # Euler's equations, diagonal J
        (tau_x + (I_yy - I_zz) * q * r) / I_xx,
        (tau_y + (I_zz - I_xx) * r * p) / I_yy,
        (tau_z + (I_xx - I_yy) * p * q) / I_zz,
    ]


def _trim(xi: torch.Tensor) -> torch.Tensor:
    hover = xi[..., 0:1] * (G / 4.0)
    return hover.expand(*xi.shape[:-1], 4).clone()


def make() -> System:
    nominal = as_vector([0.027, 16.571710e-6, 16.655602e-6, 29.261652e-6])
    names = ("m", "I_xx", "I_yy", "I_zz")
    params = ParamSpace(
        names=names,
        units=("kg", "kg m^2", "kg m^2", "kg m^2"),
        nominal=nominal,
        low=0.5 * nominal,
        high=1.5 * nominal,
        ood={"x1.5": 1.5 * nominal},
        positive=frozenset(names),
    )
    ang, rate = 0.5, 2.0
    return System(
        name="uav",
        description="Crazyflie 2 quadrotor, 12 states, four rotor thrusts, hover at the origin",
        state_names=("x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "p", "q", "r"),
        state_units=("m", "m", "m", "rad", "rad", "rad", "m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s"),
        input_names=("f1", "f2", "f3", "f4"),
        input_units=("N",) * 4,
        params=params,
        box=(
            as_vector([-1.0] * 3 + [-ang] * 3 + [-1.0] * 3 + [-rate] * 3),
            as_vector([1.0] * 3 + [ang] * 3 + [1.0] * 3 + [rate] * 3),
        ),
        u_low=as_vector([0.0] * 4),
        u_high=as_vector([F_MAX] * 4),
        dt=0.01,
        horizon=500,
        dynamics=dynamics,
        trim=_trim,
        notes=("inputs are rotor thrusts; hover needs m g / 4 per rotor (0.0993 N at 1.5x mass, of 0.16 N)",),
        lqr_r=LQR_R,
        train_defaults=TRAIN_DEFAULTS,
        report_slices=REPORT_SLICES,
        adapt_steps=(1, 2, 5, 10, 20, 50),
    )
