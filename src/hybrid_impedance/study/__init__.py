"""Studies: parameter sweeps and Monte-Carlo robustness runs of a scenario, on Dask, resumable.

A :class:`StudySpec` (a TOML file, :mod:`hybrid_impedance.study.spec`) names a scenario, a parameter space
(grid, random or Latin hypercube over its overrides, the controller's gains and the study's knobs), seeds and
the criteria to keep; :func:`run_study` runs what its folder does not hold yet on a Dask cluster (an embedded
``LocalCluster`` by default) and writes each row as it finishes (:mod:`hybrid_impedance.study.rows`);
:func:`write_report` draws the rows as an HTML page. ``python -m hybrid_impedance study SPEC.toml`` and
``study report DIR`` do the same from the shell.
"""

from .report import write_report
from .rows import Row, load_rows, row_key, write_row, write_table
from .runner import KNOBS, StudyResult, apply_parameters, run_study, run_task
from .spec import SAMPLERS, Parameter, Run, StudySpec

__all__ = ["KNOBS", "SAMPLERS", "Parameter", "Row", "Run", "StudyResult", "StudySpec", "apply_parameters",
           "load_rows", "row_key", "run_study", "run_task", "write_report", "write_row", "write_table"]
