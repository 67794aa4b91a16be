"""Datasets, the flow-matching expression policy, training and real-time inference.

* :mod:`policy.dataset` (issue #6): demonstrations as LeRobot v3.0 datasets
  (pyarrow, no lerobot dependency), the crash-safe recording journal, the
  ``action`` <-> ``BodyTargets`` mapping. See ``docs/dataset.md``.
* The policy itself arrives with issue #7.
"""
