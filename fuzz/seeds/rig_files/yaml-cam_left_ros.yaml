image_width: 640
image_height: 480
camera_name: cam_left
camera_matrix:
  rows: 3
  cols: 3
  data: [812.5, 0.0, 321.25, 0.0, 810.0, 238.75, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.115, 0.032, 0.0005, -0.0002, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [812.5, 0.0, 321.25, 0.0, 0.0, 810.0, 238.75, 0.0, 0.0, 0.0, 1.0, 0.0]
# World→camera pose (not part of CameraInfo): camera 0.9 m in front of the
# origin, 20° to the left, looking at it; translation in metres.
R:
  rows: 3
  cols: 3
  data: [0.9396926207859084, 0.0, 0.3420201433256687, 0.0, -1.0, 0.0, 0.3420201433256687, 0.0, -0.9396926207859084]
T:
  rows: 3
  cols: 1
  data: [0.0, 0.0, 0.9]
