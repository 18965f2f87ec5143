"""jaxdem: batched, differentiable discrete element simulation in JAX.

Public API: :class:`~jaxdem.model.Model`, :class:`~jaxdem.simulation.Simulation`,
:func:`~jaxdem.params.make_params`, the walls in :mod:`jaxdem.walls`, the laws in
:mod:`jaxdem.contact`, effects in :mod:`jaxdem.effects`.

Importing jaxdem enables 64-bit types in JAX (``jax_enable_x64``) so that float64
is available for gradient checks; forward runs choose their dtype explicitly
(``Model.dtype``, float32 by default).
"""

import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
