"""Stage ``acquire``: scans from the chosen source into data/acquire (truth into data/ground_truth)."""
from __future__ import annotations

from nphm_core.pipeline.runner import ItemRecord, fingerprint, run_stage
from nphm_core.pipeline.stage_metrics import basic_metrics
from nphm_core.sources.acquire import (
    FolderAcquisition,
    SimulatedAcquisition,
    folder_scan_ids,
    reset_ground_truth,
    simulated_scan_ids,
    write_template_model,
)
from nphm_core.sources.config import DataParams, resolve_path
from nphm_core.sources.folder_manifest import list_folder_cached
from stages._common import finish, stage_main, start

SECTIONS = {"data": DataParams}
"""The params sections this stage validates (besides ``base``)."""


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("acquire", __doc__, SECTIONS, argv)
    data, layout, seed = context.sections["data"], context.layout, context.base.seed
    skipped: list[ItemRecord] = []
    if data.source == "folder":
        root = resolve_path(layout.root, data.root)
        # Listed afresh (the hashes are cached), so a run by hand sees the folder as it is now.
        manifest = list_folder_cached(root, layout.folder_hashes()) if root.is_dir() else None
        items, skipped, folders = folder_scan_ids(root, manifest)
        work = FolderAcquisition(layout, root, folders, data.interior, data.clutter, manifest.refused if manifest else {})
    else:
        items = simulated_scan_ids(data)
        work = SimulatedAcquisition(layout, data, seed)
    write_template_model(layout, data, seed, context.computation)
    reset_ground_truth(layout, data)
    report = run_stage(
        "acquire", layout, work, fingerprint(data, seed, context.computation), context.base.executor, items=items, skipped=skipped
    )
    metrics = basic_metrics(report)
    if data.source == "folder":
        for name in ("unreferenced", "clutter", "interior"):
            key = f"{name}_vertices_dropped"
            metrics[key] = sum(record.values.get(key, 0) for record in report.records)
    finish(context, report, metrics)


if __name__ == "__main__":
    main()
