$schema: "https://json-schema.org/draft/2020-12/schema"
title: slscan workflow configuration (config.yaml)
type: object
additionalProperties: false
properties:
  archives:
    type: array
    items: {type: string}
    default: []
    description: scan archives (folders, .zip or .tar); empty means every archive directly under data/
  results:
    type: string
    default: results
    description: where results/NAME/... is written (set by `slscan run --results`)
  mode:
    enum: [precise, paper]
    default: precise
    description: "precise: sub-pixel matching on continuous projector coordinates; paper: the published block search + SSD"
  dask:
    type: object
    default: {}
    additionalProperties: false
    properties:
      scheduler:
        type: string
        default: threads
        description: "dask scheduler inside a stage: threads, synchronous, or a dask.distributed address tcp://host:8786"
  calibrate:
    type: object
    default: {}
    additionalProperties: false
    properties:
      alpha:
        type: number
        minimum: -1
        maximum: 1
        default: -1
        description: "rectification free scaling (cv2.stereoRectify alpha): -1 keeps the raw focal length (OpenCV's default), 0 only pixels both views have, 1 every raw pixel"
      refine_extrinsics:
        enum: [auto, never, always]
        default: auto
        description: "check the calibration against the decoded correspondences; auto: refine R, T (and, where the images demand it, distortion and cx) when the epipolar check fails"
  decode:
    type: object
    default: {}
    additionalProperties: false
    properties:
      n_sigma:
        type: number
        exclusiveMinimum: 0
        default: 3.0
        description: a bit is unsure where |pattern - inverse| is below this many noise sigmas (noise estimated from the frames)
      min_modulation:
        type: number
        minimum: 0
        maximum: 1
        default: 0.2
        description: ... or below this fraction of the pixel's own white - black amplitude
      shadow_snr:
        type: number
        exclusiveMinimum: 0
        default: 4.0
        description: shadow where white - black is below this many noise sigmas
      band_rows:
        type: integer
        minimum: 16
        default: 256
        description: rows decoded at a time (bounds memory)
      min_stripe_px:
        type: number
        minimum: 0
        default: 1.25
        description: the finest code bits whose stripes the cameras see narrower than this (camera px, measured on the frames of the first pose that tells it) are left out, as their boundaries are far noisier (a stripe w px wide holds a whole pixel between its two cut ones in a share w - 1 of its phases); 0 keeps every bit
  match:
    type: object
    default: {}
    additionalProperties: false
    properties:
      z_min_mm:
        type: [number, "null"]
        default: null
        description: nearest working distance; null = from the calibration (0.5 x the rig's convergence distance)
      z_max_mm:
        type: [number, "null"]
        default: null
        description: farthest working distance; null = from the calibration (2 x the convergence distance)
      lr_tolerance_px:
        type: number
        exclusiveMinimum: 0
        default: 0.5
        description: left-right check tolerance (rectified px)
      continuity_tolerance_px:
        type: [number, "null"]
        exclusiveMinimum: 0
        default: null
        description: how far (rectified px) a disparity may lie off the line of its two matched row neighbours on one side (mixed pixels at depth edges fail); null = lr_tolerance_px
  fill:
    type: object
    default: {}
    additionalProperties: false
    properties:
      enabled:
        type: boolean
        default: true
        description: fill occlusion holes with Lanczos interpolation (filled points are marked)
      max_hole_px:
        type: integer
        minimum: 1
        default: 16
        description: widest hole (px, along a row or a column) that is filled
      lanczos_a:
        type: integer
        minimum: 1
        maximum: 4
        default: 2
        description: Lanczos kernel size a (the paper uses 2)
  triangulate:
    type: object
    default: {}
    additionalProperties: false
    properties:
      include_filled:
        type: boolean
        default: true
        description: write filled points to the per-pose PLY (marked with filled = 1)
  merge:
    type: object
    default: {}
    additionalProperties: false
    properties:
      include_filled:
        type: boolean
        default: false
        description: use filled points in the merged model
      voxel_mm:
        type: [number, "null"]
        default: null
        description: registration voxel size; null = derived from the clouds' point spacing
      cloud_voxel_mm:
        type: [number, "null"]
        default: null
        description: voxel of the merged cloud; null = two point spacings of the per-pose clouds
      use_turntable_hint:
        type: boolean
        default: true
        description: seed registration with rig.yaml's turntable hint when present
      motion:
        enum: [turntable, free]
        default: turntable
        description: "turntable: the poses differ by turns about one fixed axis (fitted, steps free); free: any rigid motion (a part moved by hand, a wobbling table)"
