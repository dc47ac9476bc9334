"""The report stage: ``OUT/map.html`` (offline web map) and ``OUT/figures/*.png``.

:func:`write_report` draws whatever the run folder holds: it needs no evaluation (the
reference layer, precisions and the sensitivity table appear only when ``evaluation.json``
exists) and tolerates missing optional files (no CAM overlays, a moved photo folder).
"""

from __future__ import annotations

from typing import Any

from damagemap.report.figures import write_figures
from damagemap.report.inputs import RunOutputs, load_outputs
from damagemap.report.summary import run_summary
from damagemap.report.webmap import write_map
from damagemap.workdir import WorkDir

__all__ = ["RunOutputs", "load_outputs", "run_summary", "write_report"]


def write_report(work: WorkDir) -> dict[str, Any]:
    """Write the map and the figures of the run in ``work``; returns a JSON-able summary."""
    out = load_outputs(work)
    result = write_map(out)
    result["figures"] = write_figures(out)
    result["evaluated"] = out.evaluation is not None
    return result
