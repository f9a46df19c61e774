# A welded T-joint (base plate, upright web, a fillet weld each side) on the turntable,
# seen from -30 to +30 degrees: each pose shows one side of the web and its weld.
workpiece: tjoint
width: 1280
height: 960
poses: 3
start_deg: -30.0
step_deg: 30.0
board_views: 40
noise: 1.0
ambient: 0.05
albedo: 0.5
specular: 0.3
shininess: 40.0
projector_blur_px: 0.6
bits: [7, 7]
seed: 3
