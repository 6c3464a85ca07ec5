"""Fault injection into a real LeRobot v3.0 dataset (the files lerobot's writer produced)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def copy(root: Path, dst: Path) -> Path:
    shutil.copytree(root, dst)
    return dst


def rewrite_data(root: Path, fn: Callable[[pa.Table], pa.Table]) -> None:
    for f in sorted((root / "data").glob("*/*.parquet")):
        pq.write_table(fn(pq.read_table(f)), f)


def set_column(table: pa.Table, name: str, values: list, type_: pa.DataType | None = None) -> pa.Table:
    i = table.schema.get_field_index(name)
    t = type_ or table.schema.field(name).type
    return table.set_column(i, pa.field(name, t), pa.array(values, t))


def edit_row_vectors(
    root: Path, key: str, episode: int, fn: Callable[[list[float], int], list[float]], ragged: bool = False
) -> None:
    """fn(row values, frame_index) -> new values for every row of ``episode``; ragged keeps a list type."""

    def go(t: pa.Table) -> pa.Table:
        rows, eps, fis = t[key].to_pylist(), t["episode_index"].to_pylist(), t["frame_index"].to_pylist()
        new = [fn(r, fi) if e == episode else r for r, e, fi in zip(rows, eps, fis, strict=True)]
        return set_column(t, key, new, pa.list_(pa.float32()) if ragged else None)

    rewrite_data(root, go)


def edit_json(path: Path, fn: Callable[[dict], None]) -> None:
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d, indent=2))
