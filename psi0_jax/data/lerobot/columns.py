"""Column-like objects to dense numpy arrays: `column_to_numpy` takes a list of lists, a numpy
array, a pyarrow Array/ChunkedArray or a lazy column such as `datasets`' `Column`, and refuses
null or ragged rows with a message naming the first bad row. The reader turns every parquet
column into numpy with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa
from jaxtyping import Shaped


def column_to_numpy(column: Any, dtype: Any = np.float32) -> Shaped[np.ndarray, "N ..."]:
    """A dense array [N] or [N, ...] from any column-like object.

    Accepts a list of lists, a numpy array (object arrays of rows included), a pyarrow
    Array/ChunkedArray (list, large_list, fixed_size_list or primitive) and lazy sequence-like
    column objects such as the `Column` that `datasets` >= 4 returns from `ds["action"]`: those
    have `len`, `__getitem__` (int or slice) and iteration but no `__array__`, so `np.array(col)`
    and `col.ndim` no longer do what code written for lists expected. Rows of unequal length
    raise ValueError naming the first offending row rather than building an object array.
    """
    if isinstance(column, pa.ChunkedArray):
        if column.num_chunks == 0:
            return np.zeros((0,), dtype)
        parts = [_arrow_to_numpy(chunk, dtype) for chunk in column.chunks]
        shapes = {part.shape[1:] for part in parts if part.shape[0]}
        if len(shapes) > 1:
            raise ValueError(f"column chunks disagree on the row shape: {sorted(shapes)}")
        return np.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]
    if isinstance(column, pa.Array):
        return _arrow_to_numpy(column, dtype)
    if isinstance(column, np.ndarray) and column.dtype != object:
        return column.astype(dtype, copy=False)
    if hasattr(column, "__array__") and not isinstance(column, np.ndarray):
        # torch/jax arrays and the like; an object result (e.g. pandas rows) is stacked below.
        array = np.asarray(column)
        if array.dtype != object:
            return array.astype(dtype, copy=False)
        column = array
    rows = _materialise_rows(column)
    if isinstance(rows, np.ndarray) and rows.dtype != object:
        return rows.astype(dtype, copy=False)  # the slice of a numpy-formatted column
    return _stack_rows(list(rows), dtype)


def _materialise_rows(column: Any) -> Sequence[Any]:
    if isinstance(column, (list, tuple, np.ndarray)):
        return column
    if not hasattr(column, "__len__"):
        return list(column)  # a plain iterable
    # One slice fetches every row in a single call on lazy columns (datasets' Column returns a
    # list); fall back to iteration for objects that only index by int.
    try:
        rows = column[:]
    except (TypeError, KeyError, IndexError, NotImplementedError, ValueError):
        rows = None
    if rows is None or rows is column or not hasattr(rows, "__len__") or len(rows) != len(column):
        return list(iter(column))
    return rows if isinstance(rows, (list, tuple, np.ndarray)) else list(iter(rows))


def _stack_rows(rows: list[Any], dtype: Any) -> np.ndarray:
    if not rows:
        return np.zeros((0,), dtype)
    if all(isinstance(row, (list, tuple)) for row in rows):
        try:  # plain nested lists of numbers: one numpy call
            return np.asarray(rows, dtype=dtype)
        except (ValueError, TypeError):
            pass  # ragged or unusual rows: go row by row for a precise message
    arrays = []
    for i, row in enumerate(rows):
        if isinstance(row, pa.Scalar):
            row = row.as_py()
        if row is None:
            raise ValueError(f"column row {i} is null")
        if isinstance(row, (pa.Array, pa.ChunkedArray)):
            array = column_to_numpy(row, dtype)
        elif isinstance(row, (list, tuple)) or hasattr(row, "__array__") or not hasattr(
                row, "__iter__"):
            try:
                array = np.asarray(row, dtype=dtype)
            except ValueError as err:  # a ragged nested list
                raise ValueError(f"column row {i} is not a dense array ({err})") from err
        else:
            # A nested lazy row (or a list); materialise it the same way as the column.
            array = column_to_numpy(row if isinstance(row, (list, tuple)) else list(row), dtype)
        if i and array.shape != arrays[0].shape:
            raise ValueError(
                f"column rows differ in shape: row {i} has {array.shape}, row 0 has "
                f"{arrays[0].shape}"
            )
        arrays.append(array)
    return np.stack(arrays)


def _arrow_to_numpy(array: pa.Array, dtype: Any) -> np.ndarray:
    if array.null_count:
        first = next(i for i, valid in enumerate(array.is_valid().to_pylist()) if not valid)
        raise ValueError(f"column row {first} is null")
    kind = array.type
    if pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind):
        if len(array) == 0:
            return np.zeros((0, getattr(kind, "list_size", 0)), dtype)
        # flatten() honours slicing (offset) of the outer array, unlike `.values`.
        values = _arrow_to_numpy(array.flatten(), dtype)
        lengths = np.asarray(array.value_lengths().to_numpy(zero_copy_only=False), np.int64)
        if (lengths != lengths[0]).any():
            bad = int(np.flatnonzero(lengths != lengths[0])[0])
            raise ValueError(
                f"column rows differ in length: row {bad} has {int(lengths[bad])} values, "
                f"row 0 has {int(lengths[0])}"
            )
        return values.reshape((len(array), int(lengths[0])) + values.shape[1:])
    return np.asarray(array.to_numpy(zero_copy_only=False)).astype(dtype, copy=False)
