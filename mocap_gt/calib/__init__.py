"""Camera calibration from a recording of a Kalibr target (aprilgrid or checkerboard).

``target_detect``: corner detection (:class:`TargetDetector`, :func:`detect_target`);
``calibrate``: reading recordings, view selection, initialisation, joint refinement, outlier
rejection (:func:`calibrate_recording`, :func:`calibrate_observations`,
:func:`model_disagreement`); ``report``: Kalibr's results-cam.txt, report PNGs, report.json.
"""
from .calibrate import (
           CalibrationOptions,
           CalibrationResult,
           calibrate_observations,
           calibrate_recording,
           model_disagreement,
           scan_recording,
)
from .target_detect import TargetDetector, TargetObservation, detect_target

__all__ = ["CalibrationOptions", "CalibrationResult", "TargetDetector", "TargetObservation",
           "calibrate_observations", "calibrate_recording", "detect_target", "model_disagreement",
           "scan_recording"]
