#!/usr/bin/env bash
# Install mocap-gt (argument: the pip target, default ".") and keep OpenCV's contrib build.
# The `aprilgrid` package (Kalibr-grid detector) depends on `opencv-python`, which would share the
# cv2 folder with opencv-contrib-python-headless; install it without dependencies instead.
set -euo pipefail
target="${1:-.}"
python -m pip install -e "$target"
python -m pip install --no-deps "aprilgrid>=0.5"
if python -m pip show opencv-python >/dev/null 2>&1; then
  python -m pip uninstall -y opencv-python
  python -m pip install --force-reinstall --no-deps opencv-contrib-python-headless
fi
python -c "import cv2; cv2.aruco.ArucoDetector; print('OpenCV', cv2.__version__, 'with contrib aruco')"
