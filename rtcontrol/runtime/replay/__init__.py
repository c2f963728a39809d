"""Read a control log back: records, events, texts, metadata; summary, figures, CSV, re-run.

One module per job, all reading the log as a stream of batches (memory bounded whatever the
log's length):

- `mcap_chunks`: the MCAP data section chunk by chunk, without the footer (a killed run's file
  reads up to its last complete chunk);
- `reader`: the channels joined back into records (`LogStream`, batch by batch; `read_log` for a
  whole small log in memory, `LogData`);
- `summary`: the numbers of a run, kept incrementally (`Summary`, `summarize`, `format_summary`);
- `figures`: decimated time series and the PNG figures (`Decimated`, `plot`);
- `export`: CSV streamed (`CsvExport`, `export_csv`);
- `rerun`: the tick re-run record by record and compared as it goes (`rerun`, `format_rerun`).

Each consumer of one pass has `add(batch, snapshot)`; the replay command feeds the summary,
figures and export from a single pass, and another output (a scene file, say) is one more
consumer of the same kind.
"""

from rtcontrol.runtime.replay.export import CsvExport, export_csv
from rtcontrol.runtime.replay.figures import Decimated, draw, plot
from rtcontrol.runtime.replay.mcap_chunks import LogError
from rtcontrol.runtime.replay.progress import Progress
from rtcontrol.runtime.replay.reader import Batch, LogData, LogSource, LogStream, open_log, read_log
from rtcontrol.runtime.replay.rerun import (
    FieldDiff,
    RerunReport,
    RerunTick,
    RerunWorkerError,
    TickFactory,
    compare_outputs,
    format_rerun,
    rerun,
)
from rtcontrol.runtime.replay.summary import Summary, format_summary, period_of, summarize

__all__ = [
    "Batch", "CsvExport", "Decimated", "FieldDiff", "LogData", "LogError", "LogSource", "LogStream",
    "Progress", "RerunReport", "RerunTick", "RerunWorkerError", "Summary", "TickFactory",
    "compare_outputs", "draw", "export_csv", "format_rerun", "format_summary", "open_log",
    "period_of", "plot", "read_log", "rerun", "summarize",
]
