"""Errors of the flow-matching policy.

:class:`PolicyError` is the root: a caller (the loop's autonomous mode, the
CLI) catches it to tell a refused request or a bad checkpoint from a bug.
(It lives here because ``policy/flow/`` is this subpackage's folder; it can
move to ``policy/errors.py`` unchanged when other policy parts need it.)
"""

from __future__ import annotations


class PolicyError(Exception):
    """Root of every error the policy raises on purpose."""


class InvalidObservationError(PolicyError, ValueError):
    """A history the policy refuses: NaN/inf, wrong shape, no frame."""


class UnknownMoodError(PolicyError, ValueError):
    """A missing (None/empty) or unknown mood label; the message lists the seven."""


class CheckpointError(PolicyError):
    """A checkpoint that is missing, unreadable, of another format, or for another dataset."""


class TrainError(PolicyError):
    """Training cannot start or resume (empty dataset, incompatible checkpoint, bad config)."""
