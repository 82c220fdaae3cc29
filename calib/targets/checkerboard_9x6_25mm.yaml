# Kalibr checkerboard: 9 x 6 INNER corners (a board of 10 x 7 squares), 25 mm squares.
# OpenCV detects it with cv2.findChessboardCorners(img, (targetCols, targetRows)) = (9, 6).
target_type: checkerboard
targetCols: 9                 # inner corners along a row (x)
targetRows: 6                 # inner corners along a column (y)
colSpacingMeters: 0.025       # [m] distance between corner columns
rowSpacingMeters: 0.025       # [m] distance between corner rows
