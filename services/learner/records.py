"""What the learner writes to the run directory each update: metrics.csv and TensorBoard events."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from tensorboardX import SummaryWriter

from common.atomic_io import atomic_write_text


class RunRecorder:
    """Appends one metrics row per PPO update; the CSV columns are fixed by the first row."""

    def __init__(self, run_dir: Path, resume_step: int | None = None):
        run_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = run_dir / "metrics.csv"
        if resume_step is not None and self.csv_path.exists():
            # Rows written after the checkpoint we resume from will be written again.
            lines = self.csv_path.read_text().splitlines(keepends=True)
            kept = lines[:1] + [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) <= resume_step]
            atomic_write_text(self.csv_path, "".join(kept))
        self._file = open(self.csv_path, "a", newline="")
        self._writer: csv.DictWriter | None = None
        self.tb = SummaryWriter(str(run_dir / "tb"))

    def record(self, step: int, values: dict[str, float]) -> None:
        row = {"step": step, **values}
        if self._writer is None:
            self._writer = csv.DictWriter(self._file, fieldnames=list(row), extrasaction="ignore")
            if self._file.tell() == 0:
                self._writer.writeheader()
        self._writer.writerow(row)
        self._file.flush()
        for name, value in values.items():
            if math.isfinite(value):  # e.g. no episode ended this round: nothing to plot
                self.tb.add_scalar(f"learner/{name}", value, step)

    def close(self) -> None:
        self._file.close()
        self.tb.close()
