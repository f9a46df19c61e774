# slscan configuration: what the scans need. Every key, with its type, range, default and
# meaning, is in src/slscan/schemas/config.schema.yaml (validated first thing).
archives: []        # empty: every archive directly under data/
mode: precise       # precise | paper
dask:
  scheduler: threads
calibrate:
  alpha: -1
  refine_extrinsics: auto
decode:
  n_sigma: 3.0
  min_modulation: 0.2
  shadow_snr: 4.0
  band_rows: 256
  min_stripe_px: 1.25  # finest bits seen narrower (camera px) are left out; 0 keeps all
match:
  z_min_mm: null
  z_max_mm: null
  lr_tolerance_px: 0.5
  continuity_tolerance_px: null   # null: lr_tolerance_px
fill:
  enabled: true
  max_hole_px: 16
  lanczos_a: 2
triangulate:
  include_filled: true
merge:
  include_filled: false
  voxel_mm: null
  cloud_voxel_mm: null
  use_turntable_hint: true
  motion: turntable   # turntable | free
