"""The MAVLink link shared by the client's transports and the mock FCU: the fast MAVLink 2 codec
of the hot messages, the one MAVLink URL grammar and free-port policy, MAVLink 2 signing, and the
fault-injection relay (netem). No flight logic, no physics.
"""
