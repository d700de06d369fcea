"""Result files: atomic writes, strict JSON, parquet with column units and file metadata.

JSON is written strictly (RFC 8259): a non-finite number (NaN, +-inf: a diverged rollout's
margin, a quantity that does not exist) is written as ``null``, never as the bare ``NaN`` /
``Infinity`` that Python's ``json`` writes by default and strict readers refuse. Every file
that holds such a value also holds the field that says why (e.g. ``status: diverged``).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["atomic_write", "dumps", "strict", "write_json", "write_parquet"]

# Parquet file metadata key of a result's provenance (cam_push.studies.provenance.record(), JSON).
PROVENANCE_KEY = b"cam_push.provenance"


def atomic_write(path: Path, write: Callable[[str], Any]) -> None:
    """``write(tmp)`` to a temporary file beside ``path``, then rename it to ``path``: a reader
    (or a run killed mid-write) never sees a half-written file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are for sharing
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def strict(obj: Any) -> Any:
    """``obj`` as plain JSON data: non-finite floats -> None, numpy scalars and arrays -> Python
    numbers and lists, tuples -> lists, mapping keys -> str."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str | int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [strict(v) for v in obj]
    tolist = getattr(obj, "tolist", None)  # numpy scalars and arrays
    if callable(tolist):
        return strict(tolist())
    return obj


def dumps(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj`` (see ``strict``); raises on anything JSON cannot hold."""
    return json.dumps(strict(obj), indent=indent, allow_nan=False)


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as strict JSON into ``path`` (atomically)."""
    text = dumps(obj) + "\n"
    atomic_write(path, lambda p: Path(p).write_text(text, encoding="utf-8"))


def write_parquet(
    path: Path,
    df,
    provenance: Mapping[str, Any] | None = None,
    units: Mapping[str, str] | None = None,
) -> None:
    """``df`` (no index) into ``path`` atomically; ``provenance`` as the file's
    ``cam_push.provenance`` metadata (JSON), ``units[column]`` as that field's ``unit``
    metadata (read back with ``pyarrow.parquet.read_schema(path).field(name).metadata``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    if units:
        fields = [
            f.with_metadata({b"unit": units[f.name].encode()}) if f.name in units else f
            for f in table.schema
        ]
        table = table.cast(pa.schema(fields, metadata=table.schema.metadata))
    if provenance is not None:
        meta = dict(table.schema.metadata or {})
        meta[PROVENANCE_KEY] = dumps(provenance, indent=None).encode()
        table = table.replace_schema_metadata(meta)
    atomic_write(path, lambda p: pq.write_table(table, p))


def read_provenance(path: Path) -> dict | None:
    """The provenance ``write_parquet`` stored in ``path`` (None: none stored)."""
    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    raw = meta.get(PROVENANCE_KEY)
    return json.loads(raw) if raw else None
