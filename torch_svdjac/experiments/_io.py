"""What every experiment writes: a CSV of its rows and matplotlib figures without a display."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Dict, List


class SettingsError(ValueError):
    """Settings (``--sigmas``, ``--trials``) that an experiment finds unusable only while running it;
    the CLI reports it as an error message, without a traceback."""


def write_rows(rows: List[Dict], path: Path) -> None:
    """One CSV row per dict (the columns are the first row's keys); creates the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only; imported lazily: an optional extra)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
