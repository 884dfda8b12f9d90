"""The report of an evaluation: JSON, Markdown, HTML, plots, failure modes and videos.

Modules: writer (report.json, report.md, failures.csv and the summary), html (report.html), plots, video (GIFs of
failures), components (p split over P_X's mixture components), failure_modes (failures grouped into modes),
risk_curve (risk over training).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf, advgym.search, advgym.estimation,
advgym.hardening, advgym.evaluation. Only advgym.cli imports it.
"""

from __future__ import annotations

from typing import Any

from advgym._compat import moved_attribute


def __getattr__(name: str) -> Any:
    # The names of the flat module ``advgym.report`` of advgym 0.1, for one release (with a DeprecationWarning).
    return moved_attribute(__name__, name)
