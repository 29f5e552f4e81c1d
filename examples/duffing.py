"""A plant family of your own in a few lines: a forced Duffing oscillator with uncertain mass.

    xdot_1 = x_2
    xdot_2 = (u - k x_1 - a x_1^3 - c x_2) / m,    m in [0.5, 2] kg (the family), k, a, c fixed

Use it wherever a built-in plant name goes, as ``FILE.py:make``:

    python -m train.run --system examples/duffing.py:make --quick --out meta.pt
    python -m train.adapt --ckpt meta.pt --xi m=1.8 --iterations 2 --out adapted.pt
    python -m certify.run --ckpt adapted.pt --system examples/duffing.py:make --out cert.json --html report.html
    python -m certify.check cert.json --system examples/duffing.py:make

The dynamics are written once with ``ops`` (``ops.sin``, ``ops.cos``, ``ops.tanh``, ...; plain + - * /
and powers need nothing): the same function is evaluated on torch tensors (training, simulation),
CasADi symbols (LQR, IPOPT) and the certifier's bound objects (the proofs). Everything else
(the LQR weights, the trim, report slices, training defaults) has defaults in :func:`systems.plant`.
"""

import systems


def dynamics(x, u, xi, ops):
    """f(x, u; xi) as a list of expressions, one per state."""
    x1, x2 = x
    (force,) = u
    (m,) = xi
    return [x2, (force - 1.0 * x1 - 0.5 * x1 ** 3 - 0.3 * x2) / m]


def make() -> systems.System:
    return systems.plant("duffing", dynamics, box=[[-2.0, -2.0], [2.0, 2.0]], u_bounds=[[-5.0], [5.0]],
                         params={"m": (0.5, 2.0)}, state_names=("position", "velocity"), input_names=("force",),
                         dt=0.01, horizon=600, description="forced Duffing oscillator with uncertain mass")
