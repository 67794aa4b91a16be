"""The MuJoCo stand-in robot.

Not built yet: it arrives with the control-loop issue (#3).
"""
