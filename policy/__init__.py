"""Datasets, the flow-matching expression policy, training and real-time inference.

* :mod:`policy.dataset` (issue #6): demonstrations as LeRobot v3.0 datasets
  (pyarrow, no lerobot dependency), the crash-safe recording journal, the
  ``action`` <-> ``BodyTargets`` mapping. See ``docs/dataset.md``.
* :mod:`policy.flow` (issue #7): the flow-matching expression policy (FiLM
  U-Net, conditional flow matching, training, chunked inference, the SYNTHETIC
  demonstrator). Needs the ``policy`` extra (torch). See ``docs/policy.md``.
"""
