# ANYmal C with a 15 cm AprilTag cube on a shaft above its base (the setup of the project brief).
# Frames and units: docs/conventions.md (metres, quaternions w, x, y, z; tag frame as apriltag_ros).
# The cube: 13 cm tag36h11 tags (outer black border) centred on five faces; the -z face holds the shaft.
tag_family: tag36h11
cube:
  edge: 0.15          # [m] cube edge
  tag_size: 0.13      # [m] outer edge of each tag's black border
  faces: {+x: 0, -x: 1, +y: 2, -y: 3, +z: 4}
mount:                # T_base_cube: cube centre 0.45 m above the base frame origin, axes parallel
  xyz: [0.0, 0.0, 0.45]
  quat_wxyz: [1.0, 0.0, 0.0, 0.0]
object:
  # Relative to this file. Points at the ANYmal C description shipped in ../shared/realdata (outside
  # the repository); for your own robot copy this file and set urdf to your URDF (absolute or relative
  # path), plus package_paths: {package_name: dir} when its package:// roots are not beside it.
  urdf: ../../shared/realdata/anymal_c_simple_description/urdf/anymal.urdf
  frame: base
  links: [base, top_shell, bottom_shell, face_front, face_rear, battery, hatch]
shaft:                # aluminium post from the top shell (z = 0.12 m) to the cube's -z face (z = 0.375 m)
  shape: cylinder
  frame: object
  xyz: [0.0, 0.0, 0.2475]
  quat_wxyz: [1.0, 0.0, 0.0, 0.0]
  radius: 0.015
  length: 0.255
