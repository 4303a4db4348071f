"""The one physics model of the vehicle (no MAVLink, no sockets): the mock FCU and every in-process
simulation integrate it.

``airframe`` (the Airframe dataclass and ``load_airframe``: TOML or the identified .mat plant, with
validation; ``airframes/antx.toml`` the default ANT-X, every assumed value commented),
``multirotor`` (the per-axis identified PBSID attitude plant, rotor lag and saturation, rigid-body
kinematics on SO(3), translation with drag, Eq. (2.15), ground contact, sensor noise, wind) and
``wind`` (steady wind and gusts).
"""
