"""Parquet tables that describe themselves: every column carries ``units`` and ``description`` as Arrow
field metadata (``pyarrow.parquet.read_schema(path).field(name).metadata``).

``units`` is a UDUNITS string ("1" for a dimensionless number, a count or a flag) or "" for a text column.
"""

from __future__ import annotations

from .files import atomic_write

TEXT = ""  # the units of a text column

# a METRICS unit in UDUNITS spelling
_UDUNITS = {"deg": "degree", "N^2 s": "N2 s"}


def udunits(unit: str) -> str:
    """A unit as the project's tables spell it ("deg", "N^2 s") in UDUNITS spelling."""
    return _UDUNITS.get(unit, unit)


def write_parquet(df, path, fields: dict) -> None:
    """Write ``df`` (no index) as Parquet, atomically, with ``fields[column] = (units, description)`` as the
    metadata of each column; a column without an entry is a ValueError (the table would not describe it)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    missing = [c for c in table.column_names if c not in fields]
    if missing:
        raise ValueError(f"no units/description for the column(s) {', '.join(missing)}")
    schema = pa.schema([f.with_metadata({b"units": fields[f.name][0].encode(),
                                         b"description": fields[f.name][1].encode()}) for f in table.schema],
                       metadata=table.schema.metadata)
    table = table.cast(schema)
    atomic_write(path, lambda p: pq.write_table(table, p))


def field_metadata(path) -> dict:
    """``{column: {"units": ..., "description": ...}}`` of a Parquet file's schema."""
    import pyarrow.parquet as pq

    schema = pq.read_schema(path)
    return {f.name: {k.decode(): v.decode() for k, v in (f.metadata or {}).items()} for f in schema}
