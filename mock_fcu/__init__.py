"""Mock PX4 flight controller: a SITL-style PX4 stand-in speaking MAVLink 2 over UDP.

Modules (pure simulation apart from ``server``):

- :mod:`mock_fcu.params`         PX4 parameters, types and MAVLink encoding.
- :mod:`mock_fcu.vehicle_fsm`    PX4's commander: modes, arming, failsafes (pure, no sockets).
- :mod:`mock_fcu.px4_autopilot`  what PX4 runs onboard (rate, attitude, position controllers,
                                 land detector) wired to ``offboard.vehicles.Multirotor``.
- :mod:`mock_fcu.server`         the two UDP links, streams, commands and the clock.
- ``python -m mock_fcu`` / ``mock-fcu``: the command line.

- :mod:`mock_fcu.launch`         the one mock launcher (standard library only): ``offboard fly
                                 --mock`` and :mod:`mock_fcu.testing` start the process by it.

It depends on ``offboard.control``, ``offboard.vehicles`` and ``offboard.link``; in ``offboard``,
``offboard.commands.fly`` imports :mod:`mock_fcu.launch` (it starts the mock as a subprocess with
``--ready-file``) and ``offboard.campaign.inproc`` the pure classes it steps in process.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
