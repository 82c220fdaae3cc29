# Kalibr aprilgrid: 6 x 6 tag36h11 tags (2-bit black border, ids 0..35 from the bottom-left),
# tag edge 83 mm, gap 0.3 * tagSize = 24.9 mm. Print with kalibr_create_target_pdf and MEASURE
# the printed tag edge: set tagSize to the measured value.
target_type: aprilgrid
tagCols: 6
tagRows: 6
tagSize: 0.083      # [m] outer edge of a tag's black border
tagSpacing: 0.3     # gap between tags as a fraction of tagSize (unitless)
