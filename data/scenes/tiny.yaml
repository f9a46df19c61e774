# A small, fast scene for tests and CI: 320 x 240, two poses, a few board views.
workpiece: vessel
width: 320
height: 240
poses: 2
step_deg: 30.0
board_views: 8
noise: 1.0
projector_blur_px: 0.6
seed: 0
