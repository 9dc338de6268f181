"""Reduced-order feedback with a full-order stability certificate, and an unknown-input observer (paper §III,
eqs. 17-20). The package is split by concept: :mod:`.certificate` (the extended energy V = x^T P x of eqs. 19-20,
its exact reduction to a small LMI, the gain LMIs and the dense full-order checks), :mod:`.design` (the LQR gain,
the observer of eq. 17 and :func:`synthesize`, which certifies a chosen decay rate and returns the controller),
:mod:`.controller` (the runtime :class:`Controller` of eqs. 17-18 and its file format), :mod:`.scheduled` (the
gain-scheduled family of frozen-point controllers across the workspace, blended on the measured tip), :mod:`.feedforward`
(the dynamic feedforward: bounded inverse dynamics of a ROM with the full-order static correction), :mod:`.analysis` (the
full-order continuous and sampled-data closed-loop eigenvalues), :mod:`.lmi` (the SDP solve, Clarabel then SCS)
and :mod:`.errors`. Every name is re-exported here, so ``from softjax.control import synthesize`` and
``softjax.control.synthesize`` keep working.
"""

from __future__ import annotations

from .analysis import closed_loop_rightmost, sampled_closed_loop_eigenvalues
from .certificate import (
    ExtendedCertificate,
    ReducedCertificate,
    certified_gain,
    certify_gain,
    choose_energy_coupling,
    direct_certificate_lmi,
    energy_matrices,
    extended_certificate,
    full_order_certificate,
    max_energy_coupling,
    open_loop_rate,
    reduced_certificate,
    reduced_certificate_value,
)
from .controller import Controller, load_controller
from .design import design_observer, lqr_gain, synthesize
from .errors import ControlError, InfeasibleLMI
from .feedforward import feedforward_model, inverse_dynamics, iterated_feedforward
from .scheduled import ScheduledController, scheduling_pressures, synthesize_scheduled

__all__ = [
    "ControlError", "InfeasibleLMI", "energy_matrices", "max_energy_coupling", "choose_energy_coupling",
    "open_loop_rate", "reduced_certificate", "certified_gain", "direct_certificate_lmi", "lqr_gain",
    "design_observer", "Controller", "synthesize", "load_controller", "closed_loop_rightmost",
    "sampled_closed_loop_eigenvalues", "ExtendedCertificate", "extended_certificate", "certify_gain",
    "full_order_certificate", "reduced_certificate_value", "ScheduledController", "synthesize_scheduled",
    "scheduling_pressures", "inverse_dynamics", "feedforward_model", "iterated_feedforward",
]
