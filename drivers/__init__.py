"""Zenoh wire protocol, the driver-node framework and concrete drivers.

Not built yet: it arrives with the Zenoh drivers issue (#4).
"""
