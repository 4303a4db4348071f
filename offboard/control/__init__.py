"""The thesis's control laws, pure: numpy in, numpy out; no I/O, no asyncio, no MAVLink.

``so3`` (hat / vee, exp / log on SO(3), quaternions, the attitude error index of Eq. (5.3)),
``command_filter`` (the geometric command filter, Eq. (2.37)-(2.38)), ``outer_loop`` (the
hierarchical outer loop, Eq. (2.23), Prop. 2.2, Eq. (2.30); the geodesic one, Eq. (4.20)-(4.24)),
``inner_loop`` (the rigid-body inner loops, Eq. (2.31)-(2.35); the 2-DOF rate PID of Eq. (2.36), as
PX4's rate_control), ``position`` (the position controller, Eq. (2.16)-(2.17), and the desired
attitude), ``allocation`` (thrust and torques to the four rotors of the X frame) and ``lti`` (small
SISO state space for the plants and the tuning loops). Each law is a small class, tested beside
the thesis's equations in tests/; offboard/native/law.c is the same step compiled.
"""
