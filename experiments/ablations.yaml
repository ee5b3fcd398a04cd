# The paper's Table 4 identity ablations as DVC experiments on the current params (K = 39
# with symmetry is the workspace run itself). `make ablations` runs them, then
# `python -m tools.ablation_report` writes reports/ablations.md;
# `dvc exp show --only-changed` compares them. Format: see experiments/ict-protocol.yaml.
npm-k1:
  nphm.identity.anchors: 1
  nphm.identity.symmetric: false
k12:
  nphm.identity.anchors: 12
k26:
  nphm.identity.anchors: 26
k39-no-symmetry:
  nphm.identity.symmetric: false
