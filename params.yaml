# Parameters of every stage; each stage validates its sections at start (see
# `python -m stages.<stage> --help` for every key, its type, default and meaning).
base:
  seed: 0
  device: auto
  threads: 1                 # per item, whatever the machine: results repeat to the bit for a fixed count
  executor:
    workers: 2
    scheduler: null

data:
  source: synthetic          # synthetic | ict | folder
  subjects: 8
  expressions: [neutral_open, smile, brow_raise]
  ict_path: ../shared/data/ict-facekit/ict_facekit_light.npz
  root: scans
  scan_units: mm             # um | mm | cm | m | auto (estimated per scan from its landmarks)
  interior: drop             # folder scans: drop | keep the geometry no ray from outside reaches (teeth, eyeballs, sockets)
  clutter: drop              # folder scans: drop | keep the pieces away from the head (floor, furniture)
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
  key_light_deg: 30.0        # scans without colours: the light raised above the camera

landmarks:
  detector: mediapipe        # mediapipe | dlib
  min_confidence: 0.5
  retry: true                # no confident face on the colour render: colourless views, 6 directions x 4 turns
  confident: 0.75
  mirror: true               # average each view's landmarks with its mirror image's
  calibration_heads: 8       # template heads that measure the detector's offset from the template's landmarks; 0 = none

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
  iterations: 500
  learning_rate: 0.02
  correspondence_every: 10
  landmark_weight: 0.03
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

split:
  held_out: 2                # the last N subjects: never seen by training (evaluation fits them)

sample_sdf:
  canonical_expression: neutral_open   # a name, or a position: 0 = each subject's first expression folder
  face_points: 100000
  non_face_points: 25000
  face_distance_mm: 10.0
  pairs_per_scan: 20000
  normal_offsets: [0.01, 0.002]
  held_back_share: 0.1
  posed_face_points: 20000
  posed_non_face_points: 5000

# The neural models, small so that `make repro` trains on 2 cores; the paper's sizes are
# PAPER_IDENTITY and PAPER_EXPRESSION in nphm_core/models/config.py (and each key's --help).
nphm:
  identity:
    anchors: 39
    symmetric: true
    face_density: 1.5
    global_dim: 32
    local_dim: 16
    hidden: 64
    layers: 4
    skip_layer: 2
    pos_hidden: 64
    blend_scale: 0.01
    global_distance_sq: 0.2
    sparse_threshold: 0.00001
    softplus_beta: 100.0
    init_radius: 0.35
    init_centre: [0.0, 0.0, -0.1]
  expression:
    expression_dim: 32
    identity_dim: 16
    hidden: 128
    layers: 4
    skip_layer: 2
    softplus_beta: 100.0

npm:                         # NPM: one global identity MLP and one global deformation MLP
  identity:
    anchors: 1
    symmetric: false
    face_density: 1.5
    global_dim: 64
    local_dim: 16
    hidden: 256
    layers: 4
    skip_layer: 2
    pos_hidden: 64
    blend_scale: 0.01
    global_distance_sq: 0.2
    sparse_threshold: 0.00001
    softplus_beta: 100.0
    init_radius: 0.35
    init_centre: [0.0, 0.0, -0.1]
  expression:
    expression_dim: 32
    identity_dim: 16
    hidden: 128
    layers: 4
    skip_layer: 2
    softplus_beta: 100.0

imface:                      # ImFace-style: a backward deformation into NPM's identity network
  expression:
    expression_dim: 32
    identity_dim: 16
    hidden: 128
    layers: 4
    skip_layer: 2
    softplus_beta: 100.0

train_pca:
  identity_components: 100
  expression_components: 100
  local_components: 10
  coverage: 0.001

tune_pca:                    # the PCA fits' ridge weight, chosen on validation subjects
  validation_subjects: 2
  regularisation_grid: [0.01, 0.1, 1.0, 10.0, 100.0, 1000.0]
  metric_points: 50000

train_identity:
  optimiser:
    steps: 600
    learning_rate: 0.0005
    weight_decay: 0.01
    code_learning_rate: 0.001
    halve_every: 300
    grad_clip: 0.1
    code_init_std: 0.1
    code_max_norm: 1.0
    checkpoint_every: 100
    log_every: 10
    processes: 1
  batch_subjects: 4
  face_points: 500
  non_face_points: 150
  space_points: 150
  near_std: 0.01
  off_surface_alpha: 10.0
  weights:
    surface: 2.0
    normals: 0.3
    eikonal: 0.1
    off_surface: 0.01
    anchors: 7.5
    symmetry: 0.01
    code: 0.01
  mesh_resolution: 129
  metric_points: 50000
  previews: 4

train_expression:
  optimiser:
    steps: 600
    learning_rate: 0.0005
    weight_decay: 0.01
    code_learning_rate: 0.001
    halve_every: 300
    grad_clip: 0.1
    code_init_std: 0.1
    code_max_norm: 1.0
    checkpoint_every: 100
    log_every: 10
    processes: 1
  batch_scans: 8
  pairs: 1000
  correspondence_weight: 100.0
  code_weight: 0.00005
  backward:                   # --model imface only
    surface_points: 500
    surface_weight: 1.0

evaluate:
  methods: [nphm, npm, imface, global_pca, local_pca, flame]
  depth_size: 512
  fov_deg: 25.0
  max_incidence_deg: 80.0
  points: 5000
  noise_mm: 0.0
  min_points: 1000
  metric_points: 250000
  mesh_resolution: 129
  fit:
    identity_steps: 200
    expression_steps: 100
    learning_rate: 0.01
    halve_at: [0.5, 0.75, 0.9]
    global_regularisation: 0.01
    local_regularisation: 0.01
    symmetry_regularisation: 0.01
    expression_regularisation: 0.0001
    root_iterations: 2
    batch_points: 2500          # of evaluate.points per neural fit step (docs/method.md: half the fit time)
    linear_iterations: 15
    linear_landmark_weight: 1.0
    cutoff_mm: 10.0
