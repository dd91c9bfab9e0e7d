"""Force-control metrics of one grinding pass: the project-wide definitions in
:mod:`afrg_shared.metrics`, re-exported for the controller's job results."""

from afrg_shared.metrics import METRIC_NAMES, aggregate, force_metrics

__all__ = ["METRIC_NAMES", "aggregate", "force_metrics"]
