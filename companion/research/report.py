"""The evaluation report: ``report.md``, its sections in order, from the typed result.

Input is the :class:`~companion.research.result.EvaluationResult` that
:func:`companion.research.evaluate.run_evaluation` builds; nothing here computes a metric. The
sections are one renderer each (:mod:`companion.research.report_sections`,
:mod:`companion.research.report_estimators`); the orderings are checked in
:mod:`companion.research.orderings`, the figures drawn in :mod:`companion.research.figures`.
Adding a section is one renderer and one entry in :data:`SECTIONS`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from companion.research.report_estimators import (
    acceptance_section,
    consistency_section,
    estimators_section,
)
from companion.research.report_sections import (
    details_section,
    drift_section,
    figures_section,
    fix_quality_section,
    header_section,
    improvements_section,
    orderings_section,
    outage_section,
    protocol_section,
    run_section,
    summary_section,
    table3_section,
    table4_section,
    table5_section,
    table6_section,
    table7_section,
    variance_section,
)
from companion.research.report_text import (
    COLOURS,
    NAMES,
    comparison_depths,
    data_origin_text,
    stop_reason,
    training_depths,
)
from companion.research.result import EvaluationResult

__all__ = [
    "COLOURS",
    "NAMES",
    "SECTIONS",
    "comparison_depths",
    "data_origin_text",
    "render_markdown",
    "stop_reason",
    "training_depths",
    "write_markdown",
]

#: The report's sections, in their order.
SECTIONS: tuple[Callable[[EvaluationResult], list[str]], ...] = (
    header_section,
    summary_section,
    run_section,
    protocol_section,
    table3_section,
    table4_section,
    table5_section,
    table6_section,
    table7_section,
    drift_section,
    outage_section,
    variance_section,
    improvements_section,
    estimators_section,
    consistency_section,
    acceptance_section,
    orderings_section,
    details_section,
    fix_quality_section,
    figures_section,
)


def render_markdown(result: EvaluationResult) -> str:
    """The text of ``report.md``."""
    lines: list[str] = []
    for section in SECTIONS:
        lines += section(result)
    return "\n".join(lines) + "\n"


def write_markdown(report: Path, result: EvaluationResult) -> Path:
    """Write ``report/report.md`` from the run's result; returns its path."""
    path = report / "report.md"
    path.write_text(render_markdown(result), encoding="utf-8")
    return path
