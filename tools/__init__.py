"""Tools beside the DVC pipeline, run as ``python -m tools.<name>``: the users' (``inspect``,
``head_model``, ``export``, ``export_experiment``, ``ablation_report``) and
the project's own (``check_repro``, ``code_deps``, ``bench_tables``, ``check_env``)."""

import warnings

# dvclive depends on pynvml, a shim that warns on every import of torch that it is deprecated:
# a notice about NVIDIA bindings that says nothing about the tool run (tools/python hides it
# for the stages the same way).
warnings.filterwarnings("ignore", message="The pynvml package is deprecated", category=FutureWarning)
