"""Frame sources, stamping, encoding, the operator stream and head-rotation compensation.

Not built yet: it arrives with the camera streaming issue (#5).
"""
