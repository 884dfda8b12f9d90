"""The report of an evaluation: JSON, Markdown, HTML, plots, failure modes and videos.

Modules: writer (report.json, report.md, failures.csv and the summary), html (report.html), plots, video (GIFs of
failures), components (p split over P_X's mixture components), failure_modes (failures grouped into modes),
risk_curve (risk over training).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf, advgym.search, advgym.estimation,
advgym.hardening, advgym.evaluation. Only advgym.cli imports it.
"""
