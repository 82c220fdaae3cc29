# The built-in demo robot (mocap_gt/data/toybot) with the same 15 cm tag cube as rigs/anymal_c_cube.yaml.
# Frames and units: docs/conventions.md.
tag_family: tag36h11
cube:
  edge: 0.15
  tag_size: 0.13
  faces: {+x: 0, -x: 1, +y: 2, -y: 3, +z: 4}
mount:                # T_base_cube
  xyz: [0.0, 0.0, 0.45]
  quat_wxyz: [1.0, 0.0, 0.0, 0.0]
object:
  urdf: builtin:toybot
  frame: base
  links: [base, top_shell, battery]
shaft:                # from the top shell (z = 0.15 m) to the cube's -z face (z = 0.375 m)
  shape: cylinder
  frame: object
  xyz: [0.0, 0.0, 0.2625]
  quat_wxyz: [1.0, 0.0, 0.0, 0.0]
  radius: 0.015
  length: 0.225
