"""Virtual-patient studies: a spec of named distributions, one task per patient (plan, learn
once, K punctures per synchronizer), run on a local process pool or on Ray, rows in CSV and
Parquet, a summary and figures. See ``docs/studies.md``."""

from ppsr_core.study.backends import BACKENDS
from ppsr_core.study.results import COLUMNS, TIMING_COLUMNS, read_rows, summarise
from ppsr_core.study.runner import (
    STATES,
    TERMINAL_STATES,
    Progress,
    load_spec_file,
    read_status,
    run_study,
)
from ppsr_core.study.spec import DISTRIBUTIONS, PARAMETERS, StudySpec, parse_spec, patient_tasks

__all__ = [
    "BACKENDS",
    "COLUMNS",
    "DISTRIBUTIONS",
    "PARAMETERS",
    "STATES",
    "TERMINAL_STATES",
    "TIMING_COLUMNS",
    "Progress",
    "StudySpec",
    "load_spec_file",
    "parse_spec",
    "patient_tasks",
    "read_rows",
    "read_status",
    "run_study",
    "summarise",
]
