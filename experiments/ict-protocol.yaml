# The realistic protocol: ICT-FaceKit heads, 34 training and 6 held-out subjects, 5
# expressions each; NPHM's identity network at the paper's size (K = 39, codes
# 64 + 40 x 32, members 4 x 200), the expression networks 4 x 256 (the paper: 6 x 512,
# d_ex 200; what 2 CPU cores train in the protocol's time), trained and evaluated end to
# end: over 2 h 37 min on 2 CPU cores (docs/method.md has the stage times). The per-dataset
# training stages run as 2 torchrun processes of base.threads (1) each, so that they use
# both cores.
#
#   make repro-ict      # = python -m tools.experiments experiments/ict-protocol.yaml,
#                       #   then python -m tools.export_experiment ict-protocol
#                       #   --model models/nphm (the model that ships)
#
# Each top-level key is one DVC experiment (`dvc repro`, then `dvc exp save -n <key>`, in a
# checkout of its own under .dvc/tmp/protocols/<key>/, so that a killed run continues where
# it stopped: after its last finished stage, a training from its checkpoint); its entries are the
# params it sets over params.yaml, as dotted keys. Params that name files outside the
# project (data.ict_path) are given to the experiment as absolute paths, since it runs in
# that checkout.
ict-protocol:
  data.source: ict
  data.subjects: 40
  split.held_out: 6
  data.expressions: [neutral_open, smile, brow_raise, mouth_open, jaw_left]
  nphm.identity.hidden: 200
  nphm.identity.global_dim: 64
  nphm.identity.local_dim: 32
  npm.identity.hidden: 384
  nphm.expression.hidden: 256
  npm.expression.hidden: 256
  imface.expression.hidden: 256
  train_identity.optimiser.steps: 2000
  train_identity.optimiser.halve_every: 700
  train_identity.optimiser.processes: 2
  train_identity.batch_subjects: 8
  train_expression.optimiser.steps: 2000
  train_expression.optimiser.halve_every: 700
  train_expression.optimiser.processes: 2
  train_expression.batch_scans: 16
  evaluate.fit.identity_steps: 200
  evaluate.fit.expression_steps: 300
  evaluate.fit.batch_points: 1000
