"""The plants of the reference thesis, as functions of their physical parameters, and the
registry of the plants (:data:`PLANTS`) that scenario files name."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .._registry import Registry
from .._validation import instance, positive_scalar
from .linear import LinearModel
from .nonlinear import InputAffineModel


def spring_mass_damper(m: float = 1.0, k: float = 1.0, c: float = 0.2) -> LinearModel:
    """Spring-mass-damper, eq. (3.19): x = (position, velocity), u = force.

    ``x' = [[0, 1], [-k/m, -c/m]] x + [[0], [1/m]] u`` (Examples 3.1 and 3.3: m = 1, k = 1,
    c = 0.2).
    """
    m = positive_scalar(m, "m")
    k = positive_scalar(k, "k", allow_zero=True)
    c = positive_scalar(c, "c", allow_zero=True)
    A = np.array([[0.0, 1.0], [-k / m, -c / m]])
    B = np.array([[0.0], [1.0 / m]])
    return LinearModel(A, B, name="spring-mass-damper", state_names=["position", "velocity"],
                       input_names=["force"], state_units=["m", "m/s"], input_units=["N"])


def cart_pendulum(m: float = 1.0, M: float = 5.0, l: float = 2.0, g: float = 9.8) -> LinearModel:
    """Inverted pendulum on a cart linearised about the upright position, eq. (3.21).

    x = (cart position, cart velocity, rod angle, angular velocity), u = force on the cart;
    m is the point mass, M the cart's mass, l the rod length and g the gravity.  The thesis uses
    l = 2 in Examples 3.2 and 5.1 and l = 3 in Examples 3.4 and 4.1.
    """
    m = positive_scalar(m, "m")
    M = positive_scalar(M, "M")
    l = positive_scalar(l, "l")
    g = positive_scalar(g, "g")
    A = np.array([[0.0, 1.0, 0.0, 0.0],
                  [0.0, 0.0, -m * g / M, 0.0],
                  [0.0, 0.0, 0.0, 1.0],
                  [0.0, 0.0, g / l, 0.0]])
    B = np.array([[0.0], [1.0 / M], [0.0], [-1.0 / (M * l)]])
    return LinearModel(A, B, name="cart-pendulum",
                       state_names=["cart position", "cart velocity", "angle", "angular velocity"],
                       input_names=["force"], state_units=["m", "m/s", "rad", "rad/s"],
                       input_units=["N"])


def unicycle_drift(x: ca.SX) -> ca.SX:
    """Drift of the unicycle, f(x) = 0."""
    return ca.SX.zeros(3)


def unicycle_input_matrix(x: ca.SX) -> ca.SX:
    """g(x) of the unicycle (4.45): [[cos th, 0], [sin th, 0], [0, 1]]."""
    return ca.vertcat(ca.horzcat(ca.cos(x[2]), 0), ca.horzcat(ca.sin(x[2]), 0), ca.horzcat(0, 1))


def unicycle_dynamics(x: ca.SX, u: ca.SX) -> ca.SX:
    """The unicycle's vector field f(x, u) = g(x) u, eq. (4.45), for scenario files."""
    return ca.mtimes(unicycle_input_matrix(x), u)


def unicycle() -> InputAffineModel:
    """Non-holonomic vehicle in the plane, eq. (4.45): chi = (x, y, theta), u = (v, omega).

    Its linearisation at the origin is not stabilisable (the lateral direction cannot be moved
    to first order), so the local controller of Examples 4.2 / 5.2 is not a linear LQR.
    """
    return InputAffineModel(unicycle_drift, unicycle_input_matrix, 3, 2, name="unicycle",
                            state_names=["x", "y", "theta"], input_names=["v", "omega"],
                            state_units=["m", "m", "rad"], input_units=["m/s", "rad/s"])


def unicycle_local_controller(k1: float = 2.0, k2: float = 1.1) -> ca.Function:
    """A local controller kappa(chi) for the unicycle's dual mode (Examples 4.2, 5.2).

    No smooth kappa satisfies Assumption 4.2 with V_f = chi'chi: at chi = (0, y, 0), y != 0,
    dV_f/dt = 2 x v + 2 theta omega = 0 for every input, while (4.9) asks for
    <= -(chi'Q chi + kappa'R kappa) < 0 (Brockett's obstruction; the thesis takes its local
    controller from [68] without stating it).  This law,

        v = -k1 (x cos(theta) + y sin(theta)),   omega = -k2 theta,

    gives dV_f/dt = -2 k1 (x cos(theta) + y sin(theta))^2 - 2 k2 theta^2 <= 0, so every
    Phi = {chi'chi <= epsilon} is positively invariant, and on Phi with epsilon = 0.8 the
    defaults keep |v| <= 2 and |omega| <= 1.  It does not steer a lateral offset to zero: it
    converges to the set {theta = 0, x = 0}.
    """
    chi = ca.SX.sym("chi", 3)
    x, y, th = chi[0], chi[1], chi[2]
    u = ca.vertcat(-k1 * (x * ca.cos(th) + y * ca.sin(th)), -k2 * th)
    return ca.Function("unicycle_local", [chi], [u])


@dataclass(frozen=True)
class BuiltinPlant:
    """A plant of the thesis available by name (the name scenario files give it).

    Attributes
    ----------
    name : str
        The name scenario files use.
    build : callable
        ``build(**parameters) -> LinearModel | NonlinearModel``, keyword arguments being the
        physical parameters.
    local_law : callable, optional
        ``local_law() -> casadi.Function``: the plant's built-in nonlinear local controller
        kappa for the dual mode, when it has one (named by the plant's name).
    """

    name: str
    build: Callable[..., LinearModel | InputAffineModel]
    local_law: Callable[[], ca.Function] | None = None


def _check_plant(plant: BuiltinPlant) -> None:
    instance(plant, "plant", BuiltinPlant, "a BuiltinPlant")
    instance(plant.name, "plant.name", str, "a string")
    # collections.abc.Callable is an ABC isinstance accepts; mypy types it as a special form
    instance(plant.build, "plant.build", Callable,  # type: ignore[arg-type]
             "a function build(**parameters) -> model")


#: The plants available by name (``[plant] model = NAME``): the thesis's, and those of
#: third-party packages registered under the entry-point group ``apmpc.plants`` (a
#: BuiltinPlant, or a list of them; :mod:`apmpc._registry`).  A new one, with its local law if
#: it has one, is one entry.
PLANTS: Registry[BuiltinPlant] = Registry("plant model", "apmpc.plants", BuiltinPlant,
                                          names=lambda p: (p.name,), check=_check_plant)
for _plant in (BuiltinPlant("spring-mass-damper", spring_mass_damper),
               BuiltinPlant("cart-pendulum", cart_pendulum),
               BuiltinPlant("unicycle", unicycle, local_law=unicycle_local_controller)):
    PLANTS.add(_plant)


def builtin_local_laws() -> dict[str, Callable[[], ca.Function]]:
    """The nonlinear local laws of the registered plants, by the name of their plant."""
    return {p.name: p.local_law for p in PLANTS.entries() if p.local_law is not None}
