"""Datasets, the flow-matching expression policy, training and real-time inference.

Not built yet: the dataset format arrives with the recording issue (#6), the
policy with issue #7.
"""
