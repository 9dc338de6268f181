"""Identification of Rayleigh damping (alpha, beta) and Young's modulus from motion-capture recordings
("fit damping from logs"): recordings (C3D, CSV) in SI, frame registration, time alignment, gradient-based
fits through softjax's differentiable simulator, Gauss-Newton standard errors, synthetic recordings, and the design
of recordings that make the parameters identifiable (predicted Cramér-Rao bounds)."""

import softjax as _softjax  # noqa: F401  (float64, set by softjax)

from .recordings import MarkerRecording, RecordingError, read_markers, read_pressures, write_pressures_csv
from .registration import estimate_frame_and_offset, kabsch, rotation_matrix, rotation_vector
from .problem import PARAMETERS, Recording
from .fit import FitResult, fit_parameters
from .synthetic import synthesize_recording
from .report import plot_fit, write_identified_toml
from .design import ExperimentDesign, design_experiment, predicted_uncertainty

__all__ = [
    "MarkerRecording", "RecordingError", "read_markers", "read_pressures", "write_pressures_csv",
    "estimate_frame_and_offset", "kabsch", "rotation_matrix", "rotation_vector", "PARAMETERS", "FitResult",
    "Recording", "fit_parameters", "synthesize_recording", "plot_fit", "write_identified_toml",
    "ExperimentDesign", "design_experiment", "predicted_uncertainty",
]
