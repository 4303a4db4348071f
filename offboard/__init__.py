"""ANT-X offboard: the thesis's hierarchical / geodesic attitude law on a companion computer.

Packages by role (after rotorpy):

- ``offboard.control``   pure control laws (no I/O): SO(3), command filter, outer and inner loops,
                          position controller, allocation.
- ``offboard.vehicles``  the one physics model (identified per-axis plant, rotors, translation),
                          used by the mock FCU and by in-process simulations; airframe files.
- ``offboard.sim``       in-process simulations (chapter 5 rigid body).
- ``offboard.cli``       the ``offboard`` command.

``mock_fcu`` depends on ``offboard.control`` and ``offboard.vehicles``; nothing in ``offboard``
imports ``mock_fcu`` (``--mock`` starts it as a separate process), so there is no import cycle.
"""

__version__ = "0.1.0"
