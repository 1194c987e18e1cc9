"""The Instron force-displacement CSV of the single-HSA characterisation (`hsa fit
hsa-length`): read and checked here, fitted by :func:`hsa_cli.fitting.fit_hsa_length`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hsa_cli.config_check import number_cell
from hsa_cli.errors import InputError
from hsa_cli.inputs import csv_rows

X_COLUMNS = ("displacement_mm", "length_mm")


def read_instron_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(angle_deg, x_mm, force_N, x column name) from an Instron CSV.

    Columns: ``angle_deg``, ``force_N`` and exactly one of ``displacement_mm`` /
    ``length_mm``; other columns are ignored; rows of one angle in test order.
    """
    expected = "an Instron force-displacement CSV"
    with csv_rows(path, expected) as (header, rows_in):
        xs = [c for c in X_COLUMNS if c in header]
        missing = [c for c in ("angle_deg", "force_N") if c not in header]
        if missing or len(xs) != 1:
            what = (
                f"missing column(s) {', '.join(missing)}"
                if missing
                else "both displacement_mm and length_mm"
                if xs
                else "no displacement_mm or length_mm column"
            )
            raise InputError(
                f"{path}: {what} (expected columns angle_deg, "
                "displacement_mm or length_mm, force_N)"
            )
        cols = ("angle_deg", xs[0], "force_N")
        rows = [
            [
                number_cell(f"{path}: row {line_no}, column {c}", row[c].strip(), finite=True)
                for c in cols
            ]
            for line_no, row in rows_in
        ]
    if not rows:
        raise InputError(f"{path}: no data rows (expected force-displacement samples)")
    arr = np.array(rows)
    return arr[:, 0], arr[:, 1], arr[:, 2], xs[0]
