"""The pipeline's plumbing: every artifact path, params, the runner, atomic writes, errors,
processes and threads, fingerprints and the code each stage runs. Nothing here knows what
a scan is."""
