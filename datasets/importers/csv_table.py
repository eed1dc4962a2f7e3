"""CSV files read with pyarrow, with errors that name the file, the line and the column.

Line numbers are those of the file (the header is line 1, data row ``k`` is line ``k + 2``); a row
with the wrong number of fields, a blank line or a value that is not a number in a numeric column
is refused with its line. Empty fields and ``nan`` read as missing values (NaN).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pcsv

from sim.errors import BadInputError


@dataclass
class CsvTable:
    path: Path
    table: pa.Table

    @property
    def columns(self) -> list[str]:
        return self.table.column_names

    @property
    def rows(self) -> int:
        return self.table.num_rows

    def where(self, row: int) -> str:
        return f"{self.path}:{row + 2}"

    def where_rows(self, first: int, last: int) -> str:
        return f"{self.path}:{first + 2}" if first == last else f"{self.path}:{first + 2}-{last + 2}"

    def numbers(self, name: str) -> np.ndarray:
        """A column as float64 (NaN where empty); a value that is not a number is refused with its line."""
        column = self.table.column(name)
        if pa.types.is_integer(column.type) or pa.types.is_floating(column.type):
            return column.cast(pa.float64()).fill_null(np.nan).to_numpy()
        if pa.types.is_null(column.type):
            return np.full(self.rows, np.nan)
        for k, value in enumerate(column.to_pylist()):
            if value is None:
                continue
            try:
                float(value)
            except (TypeError, ValueError):
                raise BadInputError(f"column {name}: {str(value)[:40]!r} is not a number", where=self.where(k)) from None
        return pc.cast(column, pa.float64()).fill_null(np.nan).to_numpy()

    def integers(self, name: str) -> np.ndarray | None:
        """An integer column as int64 (exact, e.g. microsecond timestamps), or None when it is not one."""
        column = self.table.column(name)
        if pa.types.is_integer(column.type) and column.null_count == 0:
            return column.cast(pa.int64()).to_numpy()
        return None


def read_csv(path: Path, *, delimiter: str = ",") -> CsvTable:
    """The whole file; a malformed row is refused with its line number."""
    path = Path(path)
    parse = pcsv.ParseOptions(delimiter=delimiter, ignore_empty_lines=False)
    convert = pcsv.ConvertOptions(strings_can_be_null=True)
    try:
        table = pcsv.read_csv(path, parse_options=parse, convert_options=convert)
    except FileNotFoundError:
        raise BadInputError("no such file", where=str(path)) from None
    except (pa.ArrowInvalid, UnicodeDecodeError) as exc:
        raise _locate(path, parse, convert, exc) from None
    if table.num_rows == 0:
        raise BadInputError("no data rows (a header line and at least two rows are needed)", where=str(path))
    return CsvTable(path, table)


def _locate(path: Path, parse: pcsv.ParseOptions, convert: pcsv.ConvertOptions, exc: Exception) -> BadInputError:
    """Read again on one thread, where pyarrow knows the line of a bad row, to name it."""
    bad: list[tuple[int | None, str]] = []

    def handler(row) -> str:
        bad.append((row.number, row.text))
        return "error"

    try:
        pcsv.read_csv(path, parse_options=pcsv.ParseOptions(delimiter=parse.delimiter, ignore_empty_lines=False,
                                                            invalid_row_handler=handler),
                      read_options=pcsv.ReadOptions(use_threads=False), convert_options=convert)
    except (pa.ArrowInvalid, UnicodeDecodeError):
        pass
    message = str(exc).removeprefix("CSV parse error: ")
    if bad and bad[0][0] is not None:
        text = bad[0][1]
        return BadInputError(f"{message.split(': ', 1)[-1] if 'Row #' in message else message}"
                             + ("" if text else " (a blank line)"), where=f"{path}:{bad[0][0]}")
    return BadInputError(f"not a readable CSV file: {message[:300]}", where=str(path))
