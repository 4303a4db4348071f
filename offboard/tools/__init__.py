"""Vehicle tools beside the flight: the PX4 PARAM protocol client (``offboard params`` push / pull
with read-back).
"""
