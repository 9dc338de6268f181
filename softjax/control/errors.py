"""Errors of the controller synthesis (paper §III, eqs. 17-20): :class:`ControlError` for unsuitable inputs (wrong
dimensions, a model the certificate cannot use) and its subclass :class:`InfeasibleLMI` for an LMI without a
solution; both are :class:`~softjax.errors.SoftjaxError` and their messages name the cause."""

from __future__ import annotations

from ..errors import SoftjaxError

__all__ = ["ControlError", "InfeasibleLMI"]


class ControlError(SoftjaxError):
    """Controller synthesis failed (bad dimensions, unsuitable model)."""


class InfeasibleLMI(ControlError):
    """An LMI had no solution (the message names which and why)."""
