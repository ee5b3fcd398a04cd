# Parameters of every stage; each stage validates its sections at start (see
# `python -m stages.<stage> --help` for every key, its type, default and meaning).
base:
  seed: 0
  device: auto
  executor:
    workers: 2
    scheduler: null

data:
  source: synthetic          # synthetic | ict | folder
  subjects: 8
  expressions: [neutral_open, smile, brow_raise]
  ict_path: ../shared/data/ict-facekit/ict_facekit_light.npz
  root: scans
  scan_units: mm
  scanner:
    vertices: 60000
    detail_mm: 0.1
    noise_mm: 0.05
    hair: true
    hair_thickness_mm: 8.0
    holes: 6
    hole_radius_mm: 4.0
    cameras: 7
    yaw_deg: 20.0
    pitch_deg: 10.0
    roll_deg: 3.0
    translation_mm: 80.0
    identity_std: 1.0

render:
  width: 640
  height: 640
  fov_deg: 25.0
  margin: 1.15
  shading: 0.5

landmarks:
  detector: mediapipe        # mediapipe | dlib
  min_confidence: 0.5

backproject:
  max_incidence_deg: 80.0
  max_depth_jump_mm: 8.0
  edge_window_px: 2

rigid_align:
  iterations: 10
  inlier_mm: 8.0
  min_inliers: 8
  weights:
    brows: 0.3
    nose: 1.0
    eyes: 1.0
    mouth: 0.3

flame_fit:
  shape_components: 40
  scan_points: 20000
  rigid_iterations: 60
  iterations: 250
  learning_rate: 0.02
  correspondence_every: 10
  landmark_weight: 0.1
  data_weight: 1.0
  cutoff_mm: 5.0
  robust_mm: 1.0
  shape_regularisation: 0.001
  expression_regularisation: 0.001
  jaw_regularisation: 0.01
  max_landmark_error_mm: 20.0
  hair_mask: colour
  hair_colour_distance: 4.0
  anneal: 3.0

arap_refine:
  subdivisions: 1
  scan_points: 60000
  rounds: 8
  lbfgs_iterations: 15
  data_weight: 1.0
  landmark_weight: 0.01
  arap_weight: 1.0
  cutoff_mm: 3.0
  robust_mm: 0.5
  anneal: 3.0
