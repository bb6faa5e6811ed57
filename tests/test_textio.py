"""Text tables: fast path results and precise file:line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ParseError
from odoviz_server.io.textio import load_table, read_bytes, read_head, require_finite, require_increasing

P = Path("t.csv")
HEADER = b"a,b,c\n"


def table(body: bytes, ncols=3, usecols=(0, 1, 2)):
    return load_table(P, HEADER + body, ncols, usecols, delimiter=",", skip_lines=1, names=["a", "b", "c"])


def test_reads_numbers_with_crlf_blank_lines_and_trailing_space():
    got = table(b"1,2,3 \r\n\r\n4,5,6\r\n")
    assert got.tolist() == [[1, 2, 3], [4, 5, 6]]


@pytest.mark.parametrize("body,line,reason", [
    (b"1,2,3\n4,5\n", 3, "expected 3 fields, found 2"),
    (b"1,2,3\n4,5,6,7\n", 3, "expected 3 fields, found 4"),
    (b"1,x,3\n", 2, "not a number"),
    (b"1,2,3\n\n\n4,,6\n", 5, "not a number"),
])
def test_malformed_lines_are_named(body, line, reason):
    with pytest.raises(ParseError) as e:
        table(body)
    assert e.value.line == line and reason in e.value.reason and e.value.file == "t.csv"


def test_ragged_line_is_caught_even_when_only_some_columns_are_used():
    with pytest.raises(ParseError) as e:
        table(b"1,2,3\n4,5,6,7\n", usecols=(0,))
    assert e.value.line == 3


def test_whitespace_tables():
    got = load_table(P, b"1 2  3\n\t4 5 6 \n", 3, (0, 2))
    assert got.tolist() == [[1, 3], [4, 6]]


def test_header_only_means_no_data():
    with pytest.raises(ParseError, match="no data lines"):
        table(b"")


def test_read_bytes_rejects_empty_binary_and_non_utf8(tmp_path):
    cases = {"empty": b"", "blank": b"  \n\n", "nul": b"12\n3\x004\n", "latin1": b"ok\n\xff\xfe bad\n"}
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    for name, line in (("empty", None), ("blank", None), ("nul", 2), ("latin1", 2)):
        with pytest.raises(ParseError) as e:
            read_bytes(tmp_path / name)
        assert e.value.line == line


def test_bom_is_stripped(tmp_path):
    (tmp_path / "bom").write_bytes(b"\xef\xbb\xbf1,2\n")
    assert read_bytes(tmp_path / "bom") == b"1,2\n"
    assert read_head(tmp_path / "bom") == "1,2\n"


def test_finite_and_increasing_checks_name_the_line():
    data = HEADER + b"1,2,3\n\n2,nan,3\n"
    arr = table(b"1,2,3\n\n2,nan,3\n")
    with pytest.raises(ParseError) as e:
        require_finite(P, data, arr, "b", skip_lines=1)
    assert e.value.line == 4 and e.value.field == "b"
    with pytest.raises(ParseError) as e:
        require_increasing(P, HEADER + b"1\n3\n3\n", np.array([1.0, 3.0, 3.0]), skip_lines=1)
    assert e.value.line == 4
