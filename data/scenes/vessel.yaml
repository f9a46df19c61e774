# The pressure vessel on the paper's rig: 4 poses 45 degrees apart, 40 board views.
# Paper resolution is width 3856, height 2764; this default is a quicker 1280 x 960.
workpiece: vessel
width: 1280
height: 960
poses: 4
step_deg: 45.0
board_views: 40
noise: 1.0
ambient: 0.05
albedo: 0.7
specular: 0.0
projector_blur_px: 0.6
bits: [7, 7]
seed: 1
