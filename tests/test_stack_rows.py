"""rig.metrics.stack_rows: the one-call-per-row path gives what the per-key walk gives."""

from __future__ import annotations

import numpy as np

from rig.metrics import stack_rows


def _walk(rows):  # the definition: one array per key of the first row, NaN where a row lacks it
    keys = rows[0].keys() if rows else ()
    return {k: np.array([r.get(k, np.nan) for r in rows], dtype=float) for k in keys}


def _same(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
        assert a[k].dtype == np.float64 and a[k].flags.c_contiguous


def test_rows_with_the_same_keys() -> None:
    rows = [{"a": 0.1 * i, "b": i, "c": bool(i % 2)} for i in range(50)]
    _same(stack_rows(rows), _walk(rows))


def test_rows_lacking_or_adding_keys() -> None:
    rows = [{"a": 1.0, "b": 2.0}, {"a": 3.0}, {"a": 4.0, "b": 5.0, "z": 9.0}]
    _same(stack_rows(rows), _walk(rows))
    assert np.isnan(stack_rows(rows)["b"][1])


def test_one_key_none_and_empty() -> None:
    _same(stack_rows([{"a": 1.0}, {"a": 2.0}]), _walk([{"a": 1.0}, {"a": 2.0}]))
    assert stack_rows([]) == {}
    assert stack_rows([{}, {}]) == {}
