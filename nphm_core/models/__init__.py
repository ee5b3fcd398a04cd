"""The models: SDF sampling, anchors, identity and expression networks, PCA baselines, training."""
