"""Simulators the project starts: PX4 SITL.

:mod:`offboard.sitl.px4` starts a genuine PX4 SITL build that the user has (PX4's own
``make px4_sitl_default``: ``build/px4_sitl_default/bin/px4`` and ``etc/``) with its
simulation-in-hardware rigid body (SIH, airframe 10040_sihsim_quadx), configures SIH and the
rate controller from the flight's airframe file as far as SIH's model allows, waits for its
first HEARTBEAT, reads its version, and stops it again; ``offboard fly --px4-sitl DIR`` flies
against it as ``--mock`` flies against the mock FCU. The project never builds PX4.
"""
