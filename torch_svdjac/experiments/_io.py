"""What every experiment writes: a CSV of its rows and matplotlib figures without a display."""
from __future__ import annotations

import csv
import hashlib
from pathlib import Path
from typing import Dict, List

import torch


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


def level_generator(stream: str, seed: int, sigma: float) -> torch.Generator:
    """A random stream of its own for one noise level, seeded by ``(stream, seed, σ)``: a level's
    draws do not depend on which other levels the run has (``--sigmas 1.0`` reproduces the
    σ = 1.0 row of a run over many levels with the same ``--trials``)."""
    digest = hashlib.sha256(f"{stream}:{seed}:{float(sigma)!r}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") >> 1)
