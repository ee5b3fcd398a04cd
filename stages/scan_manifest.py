"""Stage ``scan_manifest``: the folder source's files listed and checked before anything
opens them, for ``acquire`` to declare in place of the folder (DVC would block on a FIFO
in it, or read a link to /dev/zero for ever). Other sources list nothing."""
from __future__ import annotations

import logging

from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.errors import ParamsError
from nphm_core.sources.config import DataParams, resolve_path
from nphm_core.sources.folder_manifest import FolderManifest, list_folder_cached
from stages._common import stage_main, start

SECTIONS = {"data": DataParams}
"""The params sections this stage validates (besides ``base``)."""

logger = logging.getLogger("scan_manifest")


@stage_main
def main(argv: list[str] | None = None) -> None:
    context = start("scan_manifest", __doc__, SECTIONS, argv)
    data, layout = context.sections["data"], context.layout
    manifest = FolderManifest([], {}, {}, {})
    if data.source == "folder":
        root = resolve_path(layout.root, data.root)
        if not root.is_dir():
            raise ParamsError(f"params: data.root: {root} is not a folder (expected <subject>/<expression>/scan.ply under it)")
        manifest = list_folder_cached(root, layout.folder_hashes())
    write_json(layout.folder_manifest(), {"source": data.source, "root": data.root, **manifest.to_json()})
    logger.info(
        "scan_manifest: %d files in %d folders, %d refused -> %s",
        len(manifest.files), len(manifest.folders), len(manifest.refused), layout.folder_manifest(),
    )  # fmt: skip


if __name__ == "__main__":
    main()
