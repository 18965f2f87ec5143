"""Worked example: a user's own pair force (a capillary bridge), one function + one registration."""

import jax.numpy as jnp
import numpy as np

import jaxdem  # noqa: F401
from jaxdem.effects import register_effect
from jaxdem.model import Model
from jaxdem.params import make_params
from jaxdem.simulation import Simulation


@register_effect(
    "capillary",
    kind="pair",
    parameters={"tension": 0.0, "bridge_range": 3e-4},
    strength_bounds=(0.0, 0.08),  # N/m: up to about water's surface tension, the range a diagnosis tries
    reach="bridge_range",  # acts across gaps: the neighbour lists' attraction_margin must cover it
    replace=True,
)
def capillary(g, c, normal, p):
    """Constant bridge force 2π R* σcosθ (``tension`` = σcosθ, N/m) while the gap is below ``bridge_range``."""
    within = g.in_range & (-g.overlap < p["bridge_range"])
    pull = 2.0 * jnp.pi * g.radius_eff * p["tension"]
    return jnp.where(within, pull, 0.0) * g.normal, jnp.zeros(3)  # along the normal: pulls i towards j


def separation_after(tension: float, steps: int = 4000) -> float:
    params = make_params(
        shear_modulus=[1e6],
        poisson=[0.3],
        density=[500.0],
        restitution=0.5,
        static_friction=0.5,
        effects={"capillary": {"tension": tension}},
    )
    model = Model(
        dt=2e-6,
        domain_lower=(-0.02,) * 3,
        domain_upper=(0.02,) * 3,
        gravity=(0, 0, 0),
        effects=("capillary",),
        attraction_margin=3e-4,
        dtype="float64",
    )
    sim = Simulation(model, [0.002, 0.002], [0, 0])
    state = sim.init(params, np.array([[-0.00205, 0, 0], [0.00205, 0, 0]]))  # 0.1 mm gap
    state = sim.run(params, state, steps)
    return float(np.linalg.norm(state.position[0, 1] - state.position[0, 0]) - 0.004)


if __name__ == "__main__":
    print(f"gap after 8 ms: without bridge {separation_after(0.0):.2e} m, with bridge {separation_after(0.07):.2e} m")
