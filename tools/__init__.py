"""Tools beside the DVC pipeline, run as ``python -m tools.<name>``: the users' (``inspect``,
``head_model``, ``export``, ``export_experiment``, ``ablation_report``) and
the project's own (``check_repro``, ``code_deps``, ``bench_tables``, ``check_env``)."""
