"""Planar quadrotor (PVTOL), stabilisation to hover at the origin.

x = (px, py, theta, vx, vy, theta_dot): horizontal and vertical position (py up), roll angle
theta (counter-clockwise, theta = 0 level) and their rates. u = (u1, u2), the two rotor thrusts
(N) along the body's up axis (-sin theta, cos theta), u1 at +arm and u2 at -arm along its
right axis (cos theta, sin theta). xi = (m, I, arm): mass, inertia about the roll axis, half the
rotor distance.

    px'        = vx
    py'        = vy
    theta'     = theta_dot
    vx'        = -(u1 + u2) sin(theta) / m
    vy'        =  (u1 + u2) cos(theta) / m - g
    theta_dot' =  arm (u1 - u2) / I

Sign convention (the standard planar quadrotor, e.g. Tedrake's Underactuated Robotics): a positive
theta tilts the thrust towards -px, and u1 > u2 turns the body towards positive theta. Numbers are
the verification literature's PVTOL benchmark: m = 4 kg, I = 0.0475 kg m^2, arm = 0.25 m, g = 9.8,
each thrust in [0, 39.2] N = [0, m g] (hover, x = 0 and u1 = u2 = m g / 2, is the equilibrium).
"""

from __future__ import annotations

import torch

from systems._base import ParamSpace, System, as_vector

G = 9.8
#: Rotor thrust limit (N): 0 <= u_i <= U_MAX = m g at nominal mass, twice the hover thrust.
U_MAX = 39.2
#: Bryson-rule R factor of the LQR baseline: r = 5 puts the fastest closed-loop eigenvalue of the
#: nominal LQR at about 65 / s (|dt lambda| = 0.65), well inside what Euler at dt = 0.01 s
#: resolves (r = 1: 146 / s; r = 0.1: 461 / s, beyond Euler's 200 / s); README, Protocol.
LQR_R = 5.0
#: Relative half-width of the training box around nominal, each parameter (README, Protocol):
#: +-30% keeps the OOD mass 1.5x outside the box (at +-50% it would be a corner of it).
SPREAD = 0.3
#: Departures from train.settings' defaults, as for the car and the UAV: the control-affine D and
#: pi_lr = 2e-4 (6 states and 2 inputs leave the generic D few samples per action direction), and
#: the safeguarded policy step with a 1 s horizon (pi_check_steps = 100), about half the nominal
#: LQR's settle time; the roll loop (65 / s) is the fast one L_pi could destabilise unseen, as
#: on the UAV.
TRAIN_DEFAULTS = {"nets": {"d_form": "affine"}, "dlearning": {"pi_lr": 2e-4, "pi_check_steps": 100}}
#: State pairs drawn as 2-D slices in reports (others held at 0): position, roll, height.
REPORT_SLICES = ((0, 1), (2, 5), (1, 4))


def dynamics(x, u, xi, ops):
    """f(x, u; xi) of the planar quadrotor (module docstring)."""
    _px, _py, theta, vx, vy, theta_dot = x
    u1, u2 = u
    m, inertia, arm = xi
    thrust = u1 + u2
    return [
        vx,
        vy,
        theta_dot,
        -thrust * ops.sin(theta) / m,
        thrust * ops.cos(theta) / m - G,
        arm * (u1 - u2) / inertia,
    ]


def _trim(xi: torch.Tensor) -> torch.Tensor:
    hover = xi[..., 0:1] * (G / 2.0)
    return hover.expand(*xi.shape[:-1], 2).clone()


def make() -> System:
    names = ("m", "I", "arm")
    nominal = as_vector([4.0, 0.0475, 0.25])
    params = ParamSpace(
        names=names,
        units=("kg", "kg m^2", "m"),
        nominal=nominal,
        low=(1.0 - SPREAD) * nominal,
        high=(1.0 + SPREAD) * nominal,
        ood={"m1.5": as_vector([6.0, 0.0475, 0.25])},
        positive=frozenset(names),
    )
    return System(
        name="pvtol",
        description="planar quadrotor (PVTOL), 6 states, two rotor thrusts, hover at the origin",
        state_names=("px", "py", "theta", "vx", "vy", "theta_dot"),
        state_units=("m", "m", "rad", "m/s", "m/s", "rad/s"),
        input_names=("u1", "u2"),
        input_units=("N", "N"),
        params=params,
        box=(as_vector([-1.0] * 6), as_vector([1.0] * 6)),
        u_low=as_vector([0.0, 0.0]),
        u_high=as_vector([U_MAX, U_MAX]),
        dt=0.01,
        horizon=500,
        dynamics=dynamics,
        trim=_trim,
        notes=("inputs are rotor thrusts; hover needs m g / 2 per rotor (29.4 N at the OOD mass 6 kg, of 39.2 N)",),
        lqr_r=LQR_R,
        train_defaults=TRAIN_DEFAULTS,
        report_slices=REPORT_SLICES,
        adapt_steps=(1, 2, 5, 10, 20),
    )
