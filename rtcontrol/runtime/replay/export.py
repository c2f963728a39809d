"""CSV export, written as the batches arrive: one CSV per channel (arrays as name_0, name_1, ...;
floats as repr, so they round-trip exactly), the events, and every text as its own file."""

from __future__ import annotations

from pathlib import Path
from typing import IO, Any

import numpy as np

from rtcontrol.runtime import log_schema as ls
from rtcontrol.runtime.record import RECORD_DTYPE
from rtcontrol.runtime.replay.reader import Batch, LogSource


def _names(fields: tuple[str, ...]) -> list[str]:
    names: list[str] = []
    for f in fields:
        shape = RECORD_DTYPE.fields[f][0].shape  # type: ignore[index]
        names.extend([f] if not shape else [f"{f}_{k}" for k in range(shape[0])])
    return names


def _columns(recs: np.ndarray, fields: tuple[str, ...]) -> list[list[str]]:
    cols: list[list[str]] = []
    for f in fields:
        a = recs[f]
        for c in ([a] if a.ndim == 1 else [a[:, k] for k in range(a.shape[1])]):
            fmt = repr if c.dtype.kind == "f" else str
            cols.append([fmt(v) for v in c.tolist()])
    return cols


def _text_file_name(t: dict[str, Any]) -> str:
    name = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(t.get("name", "text")))
    return f"text-{t.get('id', 0)}-{name}.txt"


class CsvExport:
    """Files are opened on construction; `add` appends rows; `finish(source)` writes the texts
    and returns every file written, in the order channels, events, texts."""

    def __init__(self, outdir: str | Path) -> None:
        self.out = Path(outdir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.files: dict[str, IO[str]] = {}
        for topic in ls.CHANNELS:
            if topic != "/truth":           # only once a cycle has ground truth
                self._open(topic)
        self.events = open(self.out / "events.csv", "w", encoding="utf-8")  # noqa: SIM115
        self.events.write("cycle,sec,nsec,level,name,message\n")

    def _path(self, topic: str) -> Path:
        return self.out / f"{topic.strip('/')}.csv"

    def _open(self, topic: str) -> IO[str]:
        f = open(self._path(topic), "w", encoding="utf-8")  # noqa: SIM115
        f.write(",".join(_names(ls.CHANNELS[topic].fields)) + "\n")
        self.files[topic] = f
        return f

    def add(self, b: Batch, snapshot: np.ndarray | None = None) -> None:
        r = b.records
        for topic, cd in ls.CHANNELS.items():
            recs = r[b.truth] if topic == "/truth" else r
            if len(recs) == 0:
                continue
            f = self.files.get(topic) or self._open(topic)
            f.write("".join(",".join(row) + "\n" for row in zip(*_columns(recs, cd.fields), strict=True)))
        for e in b.events:
            ts = e.get("timestamp", {})
            msg = str(e.get("message", "")).replace('"', '""')
            self.events.write(f"{e.get('cycle', '')},{ts.get('sec', '')},{ts.get('nsec', '')},"
                              f"{e.get('level', '')},{e.get('name', '')},\"{msg}\"\n")

    def close(self) -> None:
        for f in [*self.files.values(), self.events]:
            f.close()

    def finish(self, src: LogSource) -> list[Path]:
        self.close()
        files = [self._path(t) for t in ls.CHANNELS if t in self.files]
        files.append(self.out / "events.csv")
        for t in src.texts:
            path = self.out / _text_file_name(t)
            path.write_text(str(t.get("text", "")), encoding="utf-8")
            files.append(path)
        return files


def export_csv(log: LogSource, outdir: str | Path) -> list[Path]:
    """Every channel, the events and the texts of a source (read through once) into `outdir`."""
    exp = CsvExport(outdir)
    try:
        for b in log.batches():
            exp.add(b)
    finally:
        exp.close()
    return exp.finish(log)
