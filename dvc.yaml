# The pipeline DAG. Per-scan outputs persist between runs: each stage's runner reuses a
# scan's result when its params, code and upstream result are unchanged, so a killed or
# partly failed run redoes only what is missing (see nphm_core/pipeline/runner.py). Every
# command runs the project's interpreter through tools/python, whichever `dvc` started it.
# Each stage's figures (metrics/<stage>.json) are plain outputs, so that `dvc metrics show`
# and `dvc exp show` list only the headline figures, one row per method
# (metrics/headline/<method>.json, written by evaluate); `dvc metrics show
# metrics/<stage>.json` (or `diff`) gives a stage's own.
stages:
  # The folder source's scans, listed by a stage that checks each entry before opening it:
  # DVC would hash data.root itself by reading every file, and a FIFO or a link to
  # /dev/zero there never ends. It runs every time (cheap: hashes are reused while a file's
  # inode, size and time are unchanged); acquire reruns only when the listing changes.
  scan_manifest:
    cmd: tools/python -m stages.scan_manifest
    always_changed: true
    deps:
      - stages/_common.py
      - stages/scan_manifest.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/sources/config.py
      - nphm_core/sources/folder_manifest.py
    params:
      - base.threads
      - data.source
      - data.root
    outs:
      - data/scan_manifest

  acquire:
    cmd: tools/python -m stages.acquire
    deps:
      - stages/_common.py
      - stages/acquire.py
      - nphm_core/geometry/components.py
      - nphm_core/geometry/exterior.py
      - nphm_core/geometry/noise.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/subdivide.py
      - nphm_core/geometry/units.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/stage_metrics.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_cleanup.py
      - nphm_core/scans/scan_io.py
      - nphm_core/sources/acquire.py
      - nphm_core/sources/albedo.py
      - nphm_core/sources/config.py
      - nphm_core/sources/expressions.py
      - nphm_core/sources/folder_manifest.py
      - nphm_core/sources/ict.py
      - nphm_core/sources/palette.py
      - nphm_core/sources/scanner.py
      - nphm_core/sources/synthetic_head/__init__.py
      - nphm_core/sources/synthetic_head/albedo.py
      - nphm_core/sources/synthetic_head/design.py
      - nphm_core/sources/synthetic_head/expression_basis.py
      - nphm_core/sources/synthetic_head/identity_basis.py
      - nphm_core/sources/synthetic_head/landmarks.py
      - nphm_core/sources/synthetic_head/model.py
      - nphm_core/sources/synthetic_head/rig.py
      - nphm_core/sources/synthetic_head/sdf.py
      - nphm_core/sources/synthetic_head/surface.py
      - data/scan_manifest
    params:
      - base.threads
      - base.seed
      - data
    outs:
      - data/acquire:
          persist: true
      - data/ground_truth:
          persist: true
      - metrics/acquire.json:
          cache: false

  render:
    cmd: tools/python -m stages.render
    deps:
      - stages/_common.py
      - stages/render.py
      - nphm_core/frontend/alignment.py
      - nphm_core/frontend/backproject.py
      - nphm_core/frontend/config.py
      - nphm_core/frontend/landmarks/calibration.py
      - nphm_core/frontend/landmarks/detectors.py
      - nphm_core/frontend/landmarks/ibug.py
      - nphm_core/frontend/landmarks/views.py
      - nphm_core/frontend/steps.py
      - nphm_core/geometry/angles.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/units.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/stage_metrics.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/acquire
    params:
      - base.threads
      - render
    outs:
      - data/render:
          persist: true
      - previews/render:
          persist: true
      - metrics/render.json:
          cache: false

  landmarks:
    cmd: tools/python -m stages.landmarks
    deps:
      - stages/_common.py
      - stages/landmarks.py
      - nphm_core/frontend/alignment.py
      - nphm_core/frontend/backproject.py
      - nphm_core/frontend/config.py
      - nphm_core/frontend/landmarks/calibration.py
      - nphm_core/frontend/landmarks/detectors.py
      - nphm_core/frontend/landmarks/ibug.py
      - nphm_core/frontend/landmarks/views.py
      - nphm_core/frontend/metrics.py
      - nphm_core/frontend/steps.py
      - nphm_core/geometry/angles.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/units.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/stage_metrics.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/acquire
      - data/render
    params:
      - base.threads
      - base.seed
      - landmarks
      - render
    outs:
      - data/landmarks:
          persist: true
      - previews/landmarks:
          persist: true
      - metrics/landmarks.json:
          cache: false

  backproject:
    cmd: tools/python -m stages.backproject
    deps:
      - stages/_common.py
      - stages/backproject.py
      - nphm_core/frontend/alignment.py
      - nphm_core/frontend/backproject.py
      - nphm_core/frontend/config.py
      - nphm_core/frontend/landmarks/calibration.py
      - nphm_core/frontend/landmarks/detectors.py
      - nphm_core/frontend/landmarks/ibug.py
      - nphm_core/frontend/landmarks/views.py
      - nphm_core/frontend/metrics.py
      - nphm_core/frontend/steps.py
      - nphm_core/geometry/angles.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/units.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/stage_metrics.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - nphm_core/sources/config.py
      - data/acquire
      - data/render
      - data/landmarks
      - data/ground_truth
    params:
      - base.threads
      - backproject
      - data.scan_units
    outs:
      - data/backproject:
          persist: true
      - previews/backproject:
          persist: true
      - metrics/backproject.json:
          cache: false

  rigid_align:
    cmd: tools/python -m stages.rigid_align
    deps:
      - stages/_common.py
      - stages/rigid_align.py
      - nphm_core/frontend/alignment.py
      - nphm_core/frontend/backproject.py
      - nphm_core/frontend/config.py
      - nphm_core/frontend/landmarks/calibration.py
      - nphm_core/frontend/landmarks/detectors.py
      - nphm_core/frontend/landmarks/ibug.py
      - nphm_core/frontend/landmarks/views.py
      - nphm_core/frontend/metrics.py
      - nphm_core/frontend/steps.py
      - nphm_core/geometry/angles.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/units.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/stage_metrics.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/acquire
      - data/render
      - data/landmarks
      - data/backproject
      - data/ground_truth
    params:
      - base.threads
      - rigid_align
    outs:
      - data/rigid_align:
          persist: true
      - previews/rigid_align:
          persist: true
      - metrics/rigid_align.json:
          cache: false

  flame_fit:
    cmd: tools/python -m stages.flame_fit
    deps:
      - stages/_common.py
      - stages/flame_fit.py
      - nphm_core/frontend/alignment.py
      - nphm_core/frontend/backproject.py
      - nphm_core/frontend/config.py
      - nphm_core/frontend/landmarks/calibration.py
      - nphm_core/frontend/landmarks/detectors.py
      - nphm_core/frontend/landmarks/ibug.py
      - nphm_core/frontend/landmarks/views.py
      - nphm_core/frontend/metrics.py
      - nphm_core/frontend/steps.py
      - nphm_core/geometry/angles.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/subdivide.py
      - nphm_core/geometry/units.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/stage_metrics.py
      - nphm_core/pipeline/threads.py
      - nphm_core/registration/arap.py
      - nphm_core/registration/arap_refine.py
      - nphm_core/registration/config.py
      - nphm_core/registration/flame_fit.py
      - nphm_core/registration/flame_layer.py
      - nphm_core/registration/hair.py
      - nphm_core/registration/metrics.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/acquire
      - data/render
      - data/landmarks
      - data/backproject
      - data/rigid_align
      - data/ground_truth
    params:
      - base.threads
      - base.seed
      - flame_fit
    outs:
      - data/flame_fit:
          persist: true
      - previews/flame_fit:
          persist: true
      - metrics/flame_fit.json:
          cache: false

  arap_refine:
    cmd: tools/python -m stages.arap_refine
    deps:
      - stages/_common.py
      - stages/arap_refine.py
      - nphm_core/frontend/alignment.py
      - nphm_core/frontend/backproject.py
      - nphm_core/frontend/config.py
      - nphm_core/frontend/landmarks/calibration.py
      - nphm_core/frontend/landmarks/detectors.py
      - nphm_core/frontend/landmarks/ibug.py
      - nphm_core/frontend/landmarks/views.py
      - nphm_core/frontend/metrics.py
      - nphm_core/frontend/steps.py
      - nphm_core/geometry/angles.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/subdivide.py
      - nphm_core/geometry/units.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/stage_metrics.py
      - nphm_core/pipeline/threads.py
      - nphm_core/registration/arap.py
      - nphm_core/registration/arap_refine.py
      - nphm_core/registration/config.py
      - nphm_core/registration/flame_fit.py
      - nphm_core/registration/flame_layer.py
      - nphm_core/registration/hair.py
      - nphm_core/registration/metrics.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/acquire
      - data/backproject
      - data/flame_fit
      - data/ground_truth
    params:
      - base.threads
      - base.seed
      - arap_refine
    outs:
      - data/arap_refine:
          persist: true
      - previews/arap_refine:
          persist: true
      - metrics/arap_refine.json:
          cache: false

  sample_sdf:
    cmd: tools/python -m stages.sample_sdf
    deps:
      - stages/_common.py
      - stages/sample_sdf.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/regions.py
      - nphm_core/geometry/sampling.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/surface_metrics.py
      - nphm_core/geometry/units.py
      - nphm_core/models/config.py
      - nphm_core/models/sample_sdf.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - nphm_core/scans/split.py
      - data/acquire
      - data/flame_fit
      - data/arap_refine
    params:
      - base.threads
      - base.seed
      - split
      - sample_sdf
    outs:
      - data/sample_sdf:
          persist: true
      - metrics/sample_sdf.json:
          cache: false

  train_pca:
    cmd: tools/python -m stages.train_pca
    deps:
      - stages/_common.py
      - stages/train_pca.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/regions.py
      - nphm_core/geometry/sampling.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/surface_metrics.py
      - nphm_core/geometry/units.py
      - nphm_core/models/anchors.py
      - nphm_core/models/config.py
      - nphm_core/models/identity_network.py
      - nphm_core/models/pca_models.py
      - nphm_core/models/registration_regions.py
      - nphm_core/models/sample_sdf.py
      - nphm_core/models/softplus_mlp.py
      - nphm_core/models/train_identity.py
      - nphm_core/models/train_pca.py
      - nphm_core/models/training.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/acquire
      - data/arap_refine
      - data/sample_sdf
    params:
      - base.threads
      - train_pca
      - nphm.identity.anchors
      - nphm.identity.symmetric
      - nphm.identity.face_density
      - nphm.identity.blend_scale
      - nphm.identity.global_distance_sq
    outs:
      - data/train_pca
      - metrics/train_pca.json:
          cache: false

  tune_pca:
    cmd: tools/python -m stages.tune_pca
    deps:
      - stages/_common.py
      - stages/tune_pca.py
      - nphm_core/evaluation/config.py
      - nphm_core/evaluation/evaluate.py
      - nphm_core/evaluation/fit_linear.py
      - nphm_core/evaluation/fit_neural.py
      - nphm_core/evaluation/metrics.py
      - nphm_core/evaluation/report.py
      - nphm_core/evaluation/scan_pages.py
      - nphm_core/evaluation/tune_pca.py
      - nphm_core/evaluation/uncertainty.py
      - nphm_core/frontend/alignment.py
      - nphm_core/frontend/backproject.py
      - nphm_core/frontend/config.py
      - nphm_core/frontend/landmarks/calibration.py
      - nphm_core/frontend/landmarks/detectors.py
      - nphm_core/frontend/landmarks/ibug.py
      - nphm_core/frontend/landmarks/views.py
      - nphm_core/frontend/steps.py
      - nphm_core/geometry/angles.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/regions.py
      - nphm_core/geometry/sampling.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/surface_metrics.py
      - nphm_core/geometry/units.py
      - nphm_core/models/anchors.py
      - nphm_core/models/backward_deformation.py
      - nphm_core/models/config.py
      - nphm_core/models/expression_network.py
      - nphm_core/models/identity_model.py
      - nphm_core/models/identity_network.py
      - nphm_core/models/marching.py
      - nphm_core/models/pca_models.py
      - nphm_core/models/registration_regions.py
      - nphm_core/models/sample_sdf.py
      - nphm_core/models/softplus_mlp.py
      - nphm_core/models/train_expression.py
      - nphm_core/models/train_identity.py
      - nphm_core/models/train_pca.py
      - nphm_core/models/training.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/provenance.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/registration/config.py
      - nphm_core/registration/flame_fit.py
      - nphm_core/registration/flame_layer.py
      - nphm_core/registration/hair.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - nphm_core/scans/viewer.py
      - viewer/package-lock.json
      - viewer/src/viewer.js
      - data/acquire
      - data/backproject
      - data/flame_fit
      - data/arap_refine
      - data/sample_sdf
    params:
      - base.threads
      - base.seed
      - tune_pca
      - train_pca
      - nphm.identity.anchors
      - nphm.identity.symmetric
      - nphm.identity.face_density
      - nphm.identity.blend_scale
      - nphm.identity.global_distance_sq
      - evaluate.depth_size
      - evaluate.fov_deg
      - evaluate.max_incidence_deg
      - evaluate.points
      - evaluate.noise_mm
      - evaluate.min_points
      - evaluate.fit.linear_iterations
      - evaluate.fit.linear_landmark_weight
      - evaluate.fit.cutoff_mm
    outs:
      - data/tune_pca:
          persist: true
      - metrics/tune_pca.json:
          cache: false

  # The identity and expression stages run under torchrun: set
  # train_*.optimiser.processes for several processes (DDP over gloo on CPU, NCCL on GPU).
  train_identity:
    cmd: tools/python -m stages._torchrun --standalone --nproc-per-node=${train_identity.optimiser.processes} -m stages.train_identity --model nphm
    deps: &identity_deps
      - stages/_common.py
      - stages/_torchrun.py
      - stages/_training.py
      - stages/train_identity.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/regions.py
      - nphm_core/geometry/sampling.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/surface_metrics.py
      - nphm_core/geometry/units.py
      - nphm_core/models/anchors.py
      - nphm_core/models/config.py
      - nphm_core/models/identity_model.py
      - nphm_core/models/identity_network.py
      - nphm_core/models/identity_report.py
      - nphm_core/models/marching.py
      - nphm_core/models/pca_models.py
      - nphm_core/models/registration_regions.py
      - nphm_core/models/sample_sdf.py
      - nphm_core/models/softplus_mlp.py
      - nphm_core/models/train_identity.py
      - nphm_core/models/training.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/acquire
      - data/flame_fit
      - data/arap_refine
      - data/sample_sdf
      - data/train_pca
    params:
      - base.threads
      - base.seed
      - base.device
      - train_identity.optimiser.steps
      - train_identity.optimiser.learning_rate
      - train_identity.optimiser.weight_decay
      - train_identity.optimiser.code_learning_rate
      - train_identity.optimiser.halve_every
      - train_identity.optimiser.grad_clip
      - train_identity.optimiser.code_init_std
      - train_identity.optimiser.code_max_norm
      - train_identity.optimiser.processes
      - train_identity.batch_subjects
      - train_identity.face_points
      - train_identity.non_face_points
      - train_identity.space_points
      - train_identity.near_std
      - train_identity.off_surface_alpha
      - train_identity.weights
      - train_identity.mesh_resolution
      - train_identity.metric_points
      - train_identity.previews
      - nphm.identity
    outs:
      - data/train_identity:
          persist: true
      - previews/train_identity:
          persist: true
      - dvclive/train_identity:
          persist: true
      - metrics/train_identity.json:
          cache: false

  train_identity_npm:
    cmd: tools/python -m stages._torchrun --standalone --nproc-per-node=${train_identity.optimiser.processes} -m stages.train_identity --model npm
    deps: *identity_deps
    params:
      - base.threads
      - base.seed
      - base.device
      - train_identity.optimiser.steps
      - train_identity.optimiser.learning_rate
      - train_identity.optimiser.weight_decay
      - train_identity.optimiser.code_learning_rate
      - train_identity.optimiser.halve_every
      - train_identity.optimiser.grad_clip
      - train_identity.optimiser.code_init_std
      - train_identity.optimiser.code_max_norm
      - train_identity.optimiser.processes
      - train_identity.batch_subjects
      - train_identity.face_points
      - train_identity.non_face_points
      - train_identity.space_points
      - train_identity.near_std
      - train_identity.off_surface_alpha
      - train_identity.weights
      - train_identity.mesh_resolution
      - train_identity.metric_points
      - train_identity.previews
      - npm.identity
    outs:
      - data/train_identity_npm:
          persist: true
      - previews/train_identity_npm:
          persist: true
      - dvclive/train_identity_npm:
          persist: true
      - metrics/train_identity_npm.json:
          cache: false

  train_expression:
    cmd: tools/python -m stages._torchrun --standalone --nproc-per-node=${train_expression.optimiser.processes} -m stages.train_expression --model nphm
    deps:
      - stages/_common.py
      - stages/_torchrun.py
      - stages/_training.py
      - stages/train_expression.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/regions.py
      - nphm_core/geometry/sampling.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/surface_metrics.py
      - nphm_core/geometry/units.py
      - nphm_core/models/anchors.py
      - nphm_core/models/backward_deformation.py
      - nphm_core/models/config.py
      - nphm_core/models/expression_network.py
      - nphm_core/models/identity_model.py
      - nphm_core/models/identity_network.py
      - nphm_core/models/marching.py
      - nphm_core/models/sample_sdf.py
      - nphm_core/models/softplus_mlp.py
      - nphm_core/models/train_expression.py
      - nphm_core/models/training.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/sample_sdf
      - data/train_identity
    params:
      - base.threads
      - base.seed
      - base.device
      - train_expression.optimiser.steps
      - train_expression.optimiser.learning_rate
      - train_expression.optimiser.weight_decay
      - train_expression.optimiser.code_learning_rate
      - train_expression.optimiser.halve_every
      - train_expression.optimiser.grad_clip
      - train_expression.optimiser.code_init_std
      - train_expression.optimiser.code_max_norm
      - train_expression.optimiser.processes
      - train_expression.batch_scans
      - train_expression.pairs
      - train_expression.correspondence_weight
      - train_expression.code_weight
      - nphm.expression
    outs:
      - data/train_expression:
          persist: true
      - dvclive/train_expression:
          persist: true
      - metrics/train_expression.json:
          cache: false

  train_expression_npm:
    cmd: tools/python -m stages._torchrun --standalone --nproc-per-node=${train_expression.optimiser.processes} -m stages.train_expression --model npm
    deps:
      - stages/_common.py
      - stages/_torchrun.py
      - stages/_training.py
      - stages/train_expression.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/regions.py
      - nphm_core/geometry/sampling.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/surface_metrics.py
      - nphm_core/geometry/units.py
      - nphm_core/models/anchors.py
      - nphm_core/models/backward_deformation.py
      - nphm_core/models/config.py
      - nphm_core/models/expression_network.py
      - nphm_core/models/identity_model.py
      - nphm_core/models/identity_network.py
      - nphm_core/models/marching.py
      - nphm_core/models/sample_sdf.py
      - nphm_core/models/softplus_mlp.py
      - nphm_core/models/train_expression.py
      - nphm_core/models/training.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/sample_sdf
      - data/train_identity_npm
    params:
      - base.threads
      - base.seed
      - base.device
      - train_expression.optimiser.steps
      - train_expression.optimiser.learning_rate
      - train_expression.optimiser.weight_decay
      - train_expression.optimiser.code_learning_rate
      - train_expression.optimiser.halve_every
      - train_expression.optimiser.grad_clip
      - train_expression.optimiser.code_init_std
      - train_expression.optimiser.code_max_norm
      - train_expression.optimiser.processes
      - train_expression.batch_scans
      - train_expression.pairs
      - train_expression.correspondence_weight
      - train_expression.code_weight
      - npm.expression
    outs:
      - data/train_expression_npm:
          persist: true
      - dvclive/train_expression_npm:
          persist: true
      - metrics/train_expression_npm.json:
          cache: false

  # ImFace-style: a backward deformation into NPM's identity network (--model imface).
  train_expression_imface:
    cmd: tools/python -m stages._torchrun --standalone --nproc-per-node=${train_expression.optimiser.processes} -m stages.train_expression --model imface
    deps:
      - stages/_common.py
      - stages/_torchrun.py
      - stages/_training.py
      - stages/train_expression.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/regions.py
      - nphm_core/geometry/sampling.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/surface_metrics.py
      - nphm_core/geometry/units.py
      - nphm_core/models/anchors.py
      - nphm_core/models/backward_deformation.py
      - nphm_core/models/config.py
      - nphm_core/models/expression_network.py
      - nphm_core/models/identity_model.py
      - nphm_core/models/identity_network.py
      - nphm_core/models/marching.py
      - nphm_core/models/sample_sdf.py
      - nphm_core/models/softplus_mlp.py
      - nphm_core/models/train_expression.py
      - nphm_core/models/training.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - data/sample_sdf
      - data/train_identity_npm
    params:
      - base.threads
      - base.seed
      - base.device
      - train_expression.optimiser.steps
      - train_expression.optimiser.learning_rate
      - train_expression.optimiser.weight_decay
      - train_expression.optimiser.code_learning_rate
      - train_expression.optimiser.halve_every
      - train_expression.optimiser.grad_clip
      - train_expression.optimiser.code_init_std
      - train_expression.optimiser.code_max_norm
      - train_expression.optimiser.processes
      - train_expression.batch_scans
      - train_expression.pairs
      - train_expression.correspondence_weight
      - train_expression.code_weight
      - train_expression.backward
      - imface.expression
    outs:
      - data/train_expression_imface:
          persist: true
      - dvclive/train_expression_imface:
          persist: true
      - metrics/train_expression_imface.json:
          cache: false

  evaluate:
    cmd: tools/python -m stages.evaluate
    deps:
      - stages/_common.py
      - stages/evaluate.py
      - nphm_core/evaluation/config.py
      - nphm_core/evaluation/evaluate.py
      - nphm_core/evaluation/fit_linear.py
      - nphm_core/evaluation/fit_neural.py
      - nphm_core/evaluation/metrics.py
      - nphm_core/evaluation/report.py
      - nphm_core/evaluation/scan_pages.py
      - nphm_core/evaluation/tune_pca.py
      - nphm_core/evaluation/uncertainty.py
      - nphm_core/frontend/alignment.py
      - nphm_core/frontend/backproject.py
      - nphm_core/frontend/config.py
      - nphm_core/frontend/landmarks/calibration.py
      - nphm_core/frontend/landmarks/detectors.py
      - nphm_core/frontend/landmarks/ibug.py
      - nphm_core/frontend/landmarks/views.py
      - nphm_core/frontend/steps.py
      - nphm_core/geometry/angles.py
      - nphm_core/geometry/normals.py
      - nphm_core/geometry/rasterise.py
      - nphm_core/geometry/raycast.py
      - nphm_core/geometry/regions.py
      - nphm_core/geometry/sampling.py
      - nphm_core/geometry/similarity.py
      - nphm_core/geometry/surface_metrics.py
      - nphm_core/geometry/units.py
      - nphm_core/models/anchors.py
      - nphm_core/models/backward_deformation.py
      - nphm_core/models/config.py
      - nphm_core/models/expression_network.py
      - nphm_core/models/identity_model.py
      - nphm_core/models/identity_network.py
      - nphm_core/models/marching.py
      - nphm_core/models/pca_models.py
      - nphm_core/models/registration_regions.py
      - nphm_core/models/sample_sdf.py
      - nphm_core/models/softplus_mlp.py
      - nphm_core/models/train_expression.py
      - nphm_core/models/train_identity.py
      - nphm_core/models/train_pca.py
      - nphm_core/models/training.py
      - nphm_core/pipeline/atomic.py
      - nphm_core/pipeline/errors.py
      - nphm_core/pipeline/layout.py
      - nphm_core/pipeline/params.py
      - nphm_core/pipeline/process.py
      - nphm_core/pipeline/provenance.py
      - nphm_core/pipeline/runner.py
      - nphm_core/pipeline/stage_code.py
      - nphm_core/pipeline/threads.py
      - nphm_core/registration/config.py
      - nphm_core/registration/flame_fit.py
      - nphm_core/registration/flame_layer.py
      - nphm_core/registration/hair.py
      - nphm_core/scans/canonical.py
      - nphm_core/scans/flame_pickle.py
      - nphm_core/scans/morphable.py
      - nphm_core/scans/previews.py
      - nphm_core/scans/render.py
      - nphm_core/scans/scan_assets.py
      - nphm_core/scans/scan_io.py
      - nphm_core/scans/split.py
      - nphm_core/scans/viewer.py
      - viewer/package-lock.json
      - viewer/src/viewer.js
      - data/acquire
      - data/backproject
      - data/flame_fit
      - data/arap_refine
      - data/train_pca
      - data/tune_pca
      - data/train_identity
      - data/train_identity_npm
      - data/train_expression
      - data/train_expression_npm
      - data/train_expression_imface
    params:
      - base.threads
      - base.seed
      - split
      - sample_sdf.canonical_expression
      - flame_fit
      - evaluate
    outs:
      - data/evaluate:
          persist: true
      - reports/evaluation.md:
          cache: false
      - reports/evaluation.png:
          cache: false
      - metrics/evaluate.json:
          cache: false
    metrics:
      - metrics/headline/nphm.json:
          cache: false
      - metrics/headline/npm.json:
          cache: false
      - metrics/headline/imface.json:
          cache: false
      - metrics/headline/global_pca.json:
          cache: false
      - metrics/headline/local_pca.json:
          cache: false
      - metrics/headline/flame.json:
          cache: false

# One training curve per loss term, titled with the model and the term (unweighted values;
# `dvc plots show` writes them offline: .dvc/config's template inlines vega).
plots:
  - dvclive/train_identity/plots/metrics/loss/total.tsv:
      x: step
      y: total
      title: "NPHM identity: weighted total loss per step (train_identity)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity/plots/metrics/loss/surface.tsv:
      x: step
      y: surface
      title: "NPHM identity: surface term per step (train_identity)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity/plots/metrics/loss/normals.tsv:
      x: step
      y: normals
      title: "NPHM identity: normals term per step (train_identity)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity/plots/metrics/loss/eikonal.tsv:
      x: step
      y: eikonal
      title: "NPHM identity: eikonal term per step (train_identity)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity/plots/metrics/loss/off_surface.tsv:
      x: step
      y: off_surface
      title: "NPHM identity: off surface term per step (train_identity)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity/plots/metrics/loss/anchors.tsv:
      x: step
      y: anchors
      title: "NPHM identity: anchors term per step (train_identity)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity/plots/metrics/loss/symmetry.tsv:
      x: step
      y: symmetry
      title: "NPHM identity: symmetry term per step (train_identity)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity/plots/metrics/loss/code.tsv:
      x: step
      y: code
      title: "NPHM identity: code term per step (train_identity)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity_npm/plots/metrics/loss/total.tsv:
      x: step
      y: total
      title: "NPM identity: weighted total loss per step (train_identity_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity_npm/plots/metrics/loss/surface.tsv:
      x: step
      y: surface
      title: "NPM identity: surface term per step (train_identity_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity_npm/plots/metrics/loss/normals.tsv:
      x: step
      y: normals
      title: "NPM identity: normals term per step (train_identity_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity_npm/plots/metrics/loss/eikonal.tsv:
      x: step
      y: eikonal
      title: "NPM identity: eikonal term per step (train_identity_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity_npm/plots/metrics/loss/off_surface.tsv:
      x: step
      y: off_surface
      title: "NPM identity: off surface term per step (train_identity_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity_npm/plots/metrics/loss/anchors.tsv:
      x: step
      y: anchors
      title: "NPM identity: anchors term per step (train_identity_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity_npm/plots/metrics/loss/symmetry.tsv:
      x: step
      y: symmetry
      title: "NPM identity: symmetry term per step (train_identity_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_identity_npm/plots/metrics/loss/code.tsv:
      x: step
      y: code
      title: "NPM identity: code term per step (train_identity_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression/plots/metrics/loss/total.tsv:
      x: step
      y: total
      title: "NPHM expression (forward): weighted total loss per step (train_expression)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression/plots/metrics/loss/correspondence.tsv:
      x: step
      y: correspondence
      title: "NPHM expression (forward): correspondence term per step (train_expression)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression/plots/metrics/loss/code.tsv:
      x: step
      y: code
      title: "NPHM expression (forward): code term per step (train_expression)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression_npm/plots/metrics/loss/total.tsv:
      x: step
      y: total
      title: "NPM expression (forward): weighted total loss per step (train_expression_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression_npm/plots/metrics/loss/correspondence.tsv:
      x: step
      y: correspondence
      title: "NPM expression (forward): correspondence term per step (train_expression_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression_npm/plots/metrics/loss/code.tsv:
      x: step
      y: code
      title: "NPM expression (forward): code term per step (train_expression_npm)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression_imface/plots/metrics/loss/total.tsv:
      x: step
      y: total
      title: "ImFace-style expression (backward): weighted total loss per step (train_expression_imface)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression_imface/plots/metrics/loss/correspondence.tsv:
      x: step
      y: correspondence
      title: "ImFace-style expression (backward): correspondence term per step (train_expression_imface)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression_imface/plots/metrics/loss/surface.tsv:
      x: step
      y: surface
      title: "ImFace-style expression (backward): surface term per step (train_expression_imface)"
      x_label: training step
      y_label: loss
  - dvclive/train_expression_imface/plots/metrics/loss/code.tsv:
      x: step
      y: code
      title: "ImFace-style expression (backward): code term per step (train_expression_imface)"
      x_label: training step
      y_label: loss
