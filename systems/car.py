"""Single-track car (CommonRoad ST model) in path-tracking error coordinates.

x = (s_xe, s_ye, delta, v_e, psi_e, psi_e_dot, beta), u = (steering rate v_delta, acceleration a_x),
xi = (a, b, m, I_z, p_dy1). The reference is a point moving at v_ref = V_REF along a straight path
(omega_ref = 0, heading 0 in path coordinates), so x* = 0, u* = 0 is an equilibrium of every
plant in the family. With v = v_ref + v_e, psi_dot = psi_e_dot and l = a + b:

    s_xe'      = v cos(psi_e + beta) - v_ref
    s_ye'      = v sin(psi_e + beta)
    delta'     = v_delta
    v_e'       = a_x
    psi_e'     = psi_e_dot
    psi_e_dot' = mu m / (I_z l) * ( -(a^2 F_f + b^2 F_r) psi_dot / v + (b F_r - a F_f) beta + a F_f delta )
    beta'      = (mu (b F_r - a F_f) / (v^2 l) - 1) psi_dot - mu (F_r + F_f) beta / (v l) + mu F_f delta / (v l)

with load-dependent axle stiffnesses F_f = C_S (g b - a_x h_s), F_r = C_S (g a + a_x h_s): the
dynamic branch of CommonRoad's ``vehicle_dynamics_st`` (valid for v > 0.1 m/s; the state box keeps
v >= v_ref - 2 = 8 m/s).

Parameters. Every number comes from ``vehiclemodels.parameters_vehicle2`` (BMW 320i). CommonRoad
sets the cornering stiffness C_S = -p_ky1 / p_dy1 and the friction mu = p_dy1, so p_dy1 cancels
(mu C_S = -p_ky1). Here C_S is held at its nominal value (-p_ky1 / p_dy1 at vehicle 2's numbers)
and p_dy1 acts as mu alone, so that varying p_dy1 changes the dynamics. Mass enters only through
psi_e_dot' (it cancels from beta', as in CommonRoad).
"""

from __future__ import annotations

import torch
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2

from systems._base import ParamSpace, System, as_vector

G = 9.81
#: Reference speed of the path point (m/s); see README, Protocol.
V_REF = 10.0
#: Longitudinal acceleration bound (m/s^2); CommonRoad's own limit is inactive inside the box.
A_MAX = 4.0

_VEHICLE = parameters_vehicle2()
#: Nominal cornering stiffness (1/rad), held fixed while p_dy1 varies as the friction mu.
C_S = -_VEHICLE.tire.p_ky1 / _VEHICLE.tire.p_dy1
#: Height of the centre of mass (m), fixed.
H_S = _VEHICLE.h_s
#: Departures from train.settings' defaults. Measured on the car at -50% (4 D-learning iterations
#: from the LQR-regressed policy): with the generic D and pi_lr = 1e-3 the tracking error rose from
#: 2.8 m to 18.6 m; with the control-affine D and pi_lr = 2e-4 it fell to 0.51 m. The 7- and
#: 12-state plants leave the generic D too few samples to get the action dependence right.
#: The safeguard's horizon (pi_check_steps = 300, 3 s) is about half the car's LQR settle time.
TRAIN_DEFAULTS = {"nets": {"d_form": "affine"}, "dlearning": {"pi_lr": 2e-4, "pi_check_steps": 300}}
#: State pairs drawn as 2-D slices in reports (others held at 0).
REPORT_SLICES = ((1, 4), (4, 5), (0, 3))
NOMINAL = {
    "a": _VEHICLE.a,
    "b": _VEHICLE.b,
    "m": _VEHICLE.m,
    "I_z": _VEHICLE.I_z,
    "p_dy1": _VEHICLE.tire.p_dy1,
}


def dynamics(x, u, xi, ops):
    """f(x, u; xi) of the path-tracking error dynamics (module docstring)."""
    _s_xe, _s_ye, delta, v_e, psi_e, psi_e_dot, beta = x
    v_delta, a_x = u
    a, b, m, I_z, mu = xi
    v = v_e + V_REF
    l = a + b
    F_f = C_S * (G * b - a_x * H_S)
    F_r = C_S * (G * a + a_x * H_S)
    k = mu * m / (I_z * l)
    psi_ddot = k * (-(a**2 * F_f + b**2 * F_r) * psi_e_dot / v + (b * F_r - a * F_f) * beta + a * F_f * delta)
    beta_dot = (
        (mu * (b * F_r - a * F_f) / (v**2 * l) - 1.0) * psi_e_dot
        - mu * (F_r + F_f) * beta / (v * l)
        + mu * F_f * delta / (v * l)
    )
    heading = psi_e + beta
    return [
        v * ops.cos(heading) - V_REF,
        v * ops.sin(heading),
        v_delta,
        a_x,
        psi_e_dot,
        psi_ddot,
        beta_dot,
    ]


def tracking_error(x: torch.Tensor) -> torch.Tensor:
    """The car's metric: mean over the run of |(s_xe, s_ye)|, per trajectory; x (T+1, B, n_x) -> (B,)."""
    return x[..., :2].norm(dim=-1).mean(dim=0)


def _trim(xi: torch.Tensor) -> torch.Tensor:
    return torch.zeros(*xi.shape[:-1], 2, dtype=xi.dtype)


def make() -> System:
    names = ("a", "b", "m", "I_z", "p_dy1")
    nominal = as_vector([NOMINAL[n] for n in names])
    params = ParamSpace(
        names=names,
        units=("m", "m", "kg", "kg m^2", "1"),
        nominal=nominal,
        low=0.5 * nominal,
        high=1.5 * nominal,
        ood={"minus50": 0.5 * nominal, "plus50": 1.5 * nominal},
        positive=frozenset(names),
    )
    sv = _VEHICLE.steering
    return System(
        name="car",
        description=f"CommonRoad single-track car (vehicle 2), path-tracking error dynamics at v_ref = {V_REF:g} m/s",
        state_names=("s_xe", "s_ye", "delta", "v_e", "psi_e", "psi_e_dot", "beta"),
        state_units=("m", "m", "rad", "m/s", "rad", "rad/s", "rad"),
        input_names=("v_delta", "a_x"),
        input_units=("rad/s", "m/s^2"),
        params=params,
        box=(as_vector([-2.0, -2.0, -0.4, -2.0, -0.6, -1.0, -0.3]), as_vector([2.0, 2.0, 0.4, 2.0, 0.6, 1.0, 0.3])),
        u_low=as_vector([sv.v_min, -A_MAX]),
        u_high=as_vector([sv.v_max, A_MAX]),
        dt=0.01,
        horizon=1000,
        dynamics=dynamics,
        trim=_trim,
        notes=(
            "C_S held at nominal; p_dy1 acts as the friction mu (CommonRoad's mu * C_S = -p_ky1 would cancel it)",
            "straight reference path (omega_ref = 0) so that x* = 0 is an equilibrium for every xi",
        ),
        lqr_r=1.0,
        train_defaults=TRAIN_DEFAULTS,
        report_slices=REPORT_SLICES,
        metric="tracking_error",
        metric_label="mean tracking error (m)",
        metric_fn=tracking_error,
        adapt_steps=(1, 2, 5, 10, 20),
    )
