"""The report stage: ``OUT/map.html`` (offline web map), ``OUT/report.pdf`` and ``OUT/figures/*.png``.

:func:`write_report` draws whatever the run folder holds: it needs no evaluation (the
reference layer, precisions and the sensitivity table appear only when ``evaluation.json``
exists) and tolerates missing optional files (no CAM overlays, a moved photo folder).
"""

from __future__ import annotations

from typing import Any

from damagemap.config import LocalizeSettings
from damagemap.localize.inputs import recorded_settings
from damagemap.report.figures import write_figures
from damagemap.report.inputs import RunOutputs, load_outputs
from damagemap.report.pdf import write_pdf
from damagemap.report.summary import run_summary
from damagemap.report.webmap import write_map
from damagemap.workdir import WorkDir

__all__ = ["RunOutputs", "load_outputs", "run_summary", "write_report"]


def write_report(work: WorkDir, settings: LocalizeSettings | None = None) -> dict[str, Any]:
    """Write the map, the PDF and the figures of the run in ``work``; returns a JSON-able summary.

    ``settings`` (for the offline basemap) default to those the run recorded in
    ``OUT/config.toml``, so a re-rendered map keeps the basemap the run was given.
    """
    if settings is None:
        settings = recorded_settings(work)
    out = load_outputs(work)
    result = write_map(out, settings.basemap, settings.basemap_max_tiles)
    result["figures"] = write_figures(out)
    result.update(write_pdf(out))
    result["evaluated"] = out.evaluation is not None
    return result
