"""Errors raised by softjax. Every error names the problem (file, field, value, element)."""

from __future__ import annotations


class SoftjaxError(Exception):
    """Base class: a user-facing problem with a one-line explanation."""


class RobotConfigError(SoftjaxError, ValueError):
    """The robot TOML is missing a field or has a value out of range."""


class MeshError(SoftjaxError, ValueError):
    """The mesh is unusable: inverted/degenerate tets, open cavities, missing groups, ..."""


class ConvergenceError(SoftjaxError, RuntimeError):
    """A nonlinear solve (Newton) did not converge; the message says why and where."""

    def __init__(self, message: str, result=None):
        super().__init__(message)
        #: the last iterate / partial result, so nothing computed is lost
        self.result = result


class ElementInversionError(ConvergenceError):
    """Some element reached J <= 0 and no step could avoid it."""


class FactorizationError(SoftjaxError, RuntimeError):
    """No sparse factorization of the tangent could be computed."""
