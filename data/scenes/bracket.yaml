# A machined (slightly shiny) bracket standing on the turntable, seen from -30 to +30 degrees.
workpiece: bracket
width: 1280
height: 960
poses: 3
start_deg: -30.0
step_deg: 30.0
board_views: 40
noise: 1.0
ambient: 0.05
albedo: 0.55
specular: 0.35
shininess: 60.0
projector_blur_px: 0.6
bits: [7, 7]
seed: 2
