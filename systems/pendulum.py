"""Inverted pendulum, theta = 0 upright.

    theta_ddot = (g / L) sin(theta) - b / (m L^2) theta_dot + u / (m L^2)

x = (theta, theta_dot), u = torque, xi = (m, L, b). The torque limit is the protocol's choice
(README, Protocol): large enough that every training-box and OOD plant is stabilisable from
|theta|, |theta_dot| <= 2 (m g L reaches 39.2 N m at m = L = 2), which a test checks.
"""

from __future__ import annotations

import math

import torch

from systems._base import DTYPE, ParamSpace, System, as_vector

G = 9.81
#: Torque limit |u| <= U_MAX (N m); see README, Protocol.
U_MAX = 50.0
#: Bryson-rule R factor of the LQR baseline (README, Protocol: LQR weights).
LQR_R = 0.05


def dynamics(x, u, xi, ops):
    """f(x, u; xi) for x = (theta, theta_dot), u = (torque,), xi = (m, L, b)."""
    theta, theta_dot = x
    (torque,) = u
    m, L, b = xi
    inertia = m * L**2
    return [theta_dot, (G / L) * ops.sin(theta) - b / inertia * theta_dot + torque / inertia]


def _trim(xi: torch.Tensor) -> torch.Tensor:
    return torch.zeros(*xi.shape[:-1], 1, dtype=xi.dtype)


def make() -> System:
    params = ParamSpace(
        names=("m", "L", "b"),
        units=("kg", "m", "N m s/rad"),
        nominal=as_vector([1.0, 1.0, 0.5]),
        low=as_vector([0.5, 0.5, 0.2]),
        high=as_vector([2.0, 2.0, 0.8]),
        in_range={"m2": as_vector([2.0, 1.0, 0.5]), "L2": as_vector([1.0, 2.0, 0.5]), "b0.8": as_vector([1.0, 1.0, 0.8])},
        ood={"ood": as_vector([3.0, 1.0, 1.0])},
        positive=frozenset({"m", "L"}),
        nonnegative=frozenset({"b"}),
    )
    return System(
        name="pendulum",
        description="inverted pendulum, theta = 0 upright, torque input",
        state_names=("theta", "theta_dot"),
        state_units=("rad", "rad/s"),
        input_names=("torque",),
        input_units=("N m",),
        params=params,
        box=(as_vector([-math.pi, -8.0]), as_vector([math.pi, 8.0])),
        u_low=as_vector([-U_MAX]),
        u_high=as_vector([U_MAX]),
        dt=0.01,
        horizon=1000,
        dynamics=dynamics,
        trim=_trim,
        initial_states=torch.tensor([[2.0, 2.0], [-2.0, 2.0], [2.0, -2.0]], dtype=DTYPE),
        notes=("Table II pairs each in-range configuration with the initial states (2,2), (-2,2), (2,-2)",),
        lqr_r=LQR_R,
    )
