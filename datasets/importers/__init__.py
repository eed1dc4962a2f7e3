"""Importers of real flight logs (docs/ARCHITECTURE.md: importers are sources like any other).

One module per format reads a file into an :class:`~datasets.importers.base.ImportedLog` (named
signals in SI units, world ENU and body FLU, measured time since the log's first row), refusing a
malformed file before anything is written; :func:`datasets.importers.base.write_import` then feeds
the same :class:`~datasets.writer.RolloutWriter` as the simulator, with gate passes and laps from
:func:`datasets.gate_events.gate_events`, and indexes the rollout.

    ulog     PX4 ULog (pyulog)                        datasets/importers/ulog.py
    ratm     "Race Against the Machine" CSV (TII)      datasets/importers/ratm_csv.py
    mocap    generic motion-capture CSV + YAML mapping datasets/importers/mocap_csv.py
"""

from __future__ import annotations

import importlib

FORMATS = {
    "ulog": "datasets.importers.ulog",
    "ratm": "datasets.importers.ratm_csv",
    "mocap": "datasets.importers.mocap_csv",
}
"""Format name (``--format``) -> the module whose ``read(path, options)`` returns an ImportedLog."""


def reader(format_name: str):
    """The ``read`` function of a format (imported on first use: pyulog only for ULog files)."""
    from sim.errors import UnknownNameError

    if format_name not in FORMATS:
        raise UnknownNameError("format", format_name, list(FORMATS))
    return importlib.import_module(FORMATS[format_name]).read


__all__ = ["FORMATS", "reader"]
