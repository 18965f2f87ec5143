"""Contact laws: pure functions of one pair (particle-particle or particle-wall).

Every law takes a :class:`~jaxdem.contact.geometry.ContactGeometry` (what the two
bodies look like at the contact), :class:`~jaxdem.contact.geometry.PairConstants`
(the mixed material parameters of the pair) and, where it needs one, the pair's
history; it returns forces/torques on body *i* and the new history. The laws
are composed in :mod:`jaxdem.contact.law` and vmapped over pairs in
:mod:`jaxdem.forces` -- nowhere else.
"""

from .geometry import ContactGeometry, ContactHistory, PairConstants, pair_constants
from .law import ContactLaw, pair_interaction

__all__ = [
    "ContactGeometry",
    "ContactHistory",
    "PairConstants",
    "pair_constants",
    "ContactLaw",
    "pair_interaction",
]
