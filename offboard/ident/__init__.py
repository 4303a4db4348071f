"""System identification of the per-axis attitude plant (thesis section 2.1, eq. (2.5)-(2.6)).

Pure math, no I/O: excitation signals (:mod:`.signals`), the identified model
(:mod:`.models`), PBSID / ARX / N4SID (:mod:`.pbsid`), validation and frequency responses
(:mod:`.validate`) and one axis end to end (:mod:`.axis`). The command ``offboard identify``
(``offboard/commands/identify.py``) reads the logs and writes the airframe.
"""

from offboard.ident.axis import METHODS, AxisResult, fit_model, identify_axis
from offboard.ident.models import DiscreteModel, IdentError, delay_input
from offboard.ident.pbsid import arx, choose_order, n4sid, pbsid
from offboard.ident.signals import doublet_3211, multisine, prbs

__all__ = ["METHODS", "AxisResult", "DiscreteModel", "IdentError", "arx", "choose_order", "delay_input",
           "doublet_3211", "fit_model", "identify_axis", "multisine", "n4sid", "pbsid", "prbs"]
