"""Camera calibration from a recording of a Kalibr target (aprilgrid or checkerboard).

``target_detect``: corner detection (:class:`TargetDetector`, :func:`detect_target`);
``scan``: reading recordings (a fixed number of frames spread evenly); ``views``: blur, spread and
information-gain view selection; ``bundle``: the joint refinement; ``calibrate``: the pipeline
(:func:`calibrate_recording`, :func:`calibrate_observations`, :func:`model_disagreement`);
``uncertainty``: projection-uncertainty maps, split halves, verdict; ``report``: Kalibr's
results-cam.txt (+ our section after it), report PNGs, report.json.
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
