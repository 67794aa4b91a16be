"""The flow-matching expression policy (issue #7); see ``docs/policy.md``.

* :mod:`policy.flow.model`: the FiLM-conditioned 1D temporal U-Net (velocity field).
* :mod:`policy.flow.transformer`: the alternative adaLN-conditioned transformer backbone (``PolicyConfig.backbone``).
* :mod:`policy.flow.matching`: flow-matching loss, Euler sampling, :class:`FlowPolicy` (net + normalisation).
* :mod:`policy.flow.data`: observation / action layouts (6D rotations), training windows from a LeRobot dataset.
* :mod:`policy.flow.train`: :func:`train` (AdamW, warm-up + cosine, EMA, validation, resumable checkpoints).
* :mod:`policy.flow.inference`: :class:`ChunkPolicy` (one chunk -> BodyTargets), :class:`AsyncChunker` (real-time chunking).
* :mod:`policy.flow.synthetic_demo`: SYNTHETIC demonstrations of the seven moods.
* :mod:`policy.flow.cli`: ``teleop-rt train`` (its benchmark, ``teleop-rt measure policy``, is teleop_rt's).

Imports torch (the ``policy`` extra); :mod:`policy.dataset` does not.
"""
