"""Camera calibration from a recording of a Kalibr target (aprilgrid or checkerboard).

``target_detect``: corner detection (:class:`TargetDetector`, :func:`detect_target`);
``calibrate``: view selection, initialisation, joint refinement, outlier rejection
(:func:`calibrate_recording`, :func:`calibrate_observations`);
``report``: Kalibr's results-cam.txt, report PNGs and report.json.
"""
from .target_detect import TargetDetector, TargetObservation, detect_target

__all__ = ["TargetDetector", "TargetObservation", "detect_target"]
