"""The per-cycle log (``log.csv``) and the summary file (``summary.json``).

The loop hands each cycle's `CycleRecord` to `CycleLog.append`, which only queues it: a writer
thread formats and writes, flushing at least every `FLUSH_EVERY_S`, so file I/O never runs on
the loop's thread, and nothing is kept in memory once written.  `close()` drains the queue and
flushes, and is called from a ``finally`` so a run that fails still leaves its log on disk.

Columns (units in the names): `plant.record.CSV_COLUMNS`.  ``fault`` is the kind of the cycle's
first fault (empty when the cycle was clean), with its phase, components and detail beside it;
``faults`` lists every fault of the cycle as kind@phase; ``bottoms`` every failing component as
``i.j.θ@where`` (where: eval, dec, decode, consistency).  The summary is not computed from this
file (`plant.stats`), so a run without a log reports the same counts.
"""
from __future__ import annotations

import csv
import json
import queue
import threading
from pathlib import Path

from khe_stage.daemon.plant.record import CSV_COLUMNS

FLUSH_EVERY_S = 0.5


class CycleLog:
    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", newline="", buffering=1 << 16)
        self._csv = csv.writer(self._fh)
        self._csv.writerow(CSV_COLUMNS)
        self._fh.flush()
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._writer, name="cyclelog", daemon=True)
        self._thread.start()

    def append(self, rec) -> None:
        self._q.put(rec)

    def _writer(self) -> None:
        while True:
            try:
                rec = self._q.get(timeout=FLUSH_EVERY_S)
            except queue.Empty:
                self._fh.flush()
                continue
            if rec is None:
                break
            self._csv.writerow(rec.csv_row())
        self._fh.flush()

    def close(self) -> None:
        if self._fh.closed:
            return
        self._q.put(None)
        self._thread.join(timeout=10)
        self._fh.flush()
        self._fh.close()


def write_summary(path, summary: dict) -> None:
    Path(path).write_text(json.dumps(summary, indent=1) + "\n")
