"""Stage ``arap_refine``: per-scan ARAP refinement of the FLAME fit on an upsampled face."""
from __future__ import annotations

import json

from nphm_core.arap_refine import ArapRefineStep, registration_topology, write_topology
from nphm_core.flame_fit import template_model
from nphm_core.layout import ScanId
from nphm_core.metrics import arap_refine_metrics
from nphm_core.params import ArapRefineParams
from nphm_core.runner import SKIPPED, ItemRecord, fingerprint, read_report, run_stage
from stages._common import finish, start, torch_threads_per_worker


def main(argv: list[str] | None = None) -> None:
    context = start("arap_refine", __doc__, {"arap_refine": ArapRefineParams}, argv)
    params, layout = context.sections["arap_refine"], context.layout
    # Scans of subjects whose FLAME fit succeeded; the others are skipped with its reason.
    items, skipped = {}, []
    for record in read_report(layout, "flame_fit").records:
        if record.ok:
            scans = json.loads(layout.flame_identity(record.item_id).read_text())["scans"]
            items.update({ScanId.parse(scan): fingerprint(record.fingerprint, scan) for scan in scans})
        else:
            reason = record.reason if record.status == SKIPPED else f"flame_fit: {record.reason}"
            skipped.append(ItemRecord(record.item, SKIPPED, reason=reason))
    if items:
        write_topology(layout, registration_topology(template_model(layout), params.subdivisions))
    report = run_stage(
        "arap_refine", layout, ArapRefineStep(layout, params, context.base.seed, torch_threads_per_worker(context, len(items))),
        fingerprint(params, context.base.seed, context.code), context.base.executor, items=items, skipped=skipped,
    )
    finish(context, report, arap_refine_metrics(layout, report, params.subdivisions))


if __name__ == "__main__":
    main()
