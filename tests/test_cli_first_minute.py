"""What a new user meets first on the command line (issue 14): progress in a log, aligned
``odoviz parsers`` columns, one wording for ``match``'s arguments, ``--out`` into a missing folder."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest

from odoviz_server.cli.common import ProgressBar
from odoviz_server.cli.demo_serve import ImagesLog
from odoviz_server.cli.main import build_parser, main


def test_progress_in_a_log_is_plain_lines_one_per_tenth() -> None:
    stream = io.StringIO()  # not a terminal
    bar = ProgressBar("demo data", stream, lines=True)
    for k in range(101):
        bar(k / 100, f"step {k}")
    bar.done("ready")
    lines = stream.getvalue().splitlines()
    assert len(lines) == 12 and "\r" not in stream.getvalue()
    assert re.match(r"demo data:   0% step 0 \(\d+\.\d s\)$", lines[0])
    assert lines[10].startswith("demo data: 100% step 100") and lines[11].startswith("demo data: ready in")
    quiet = io.StringIO()
    ProgressBar("parse", quiet)(0.5, "half")  # without lines: silent in a log, as before
    assert quiet.getvalue() == ""


def test_background_images_report_each_tenth_and_the_end() -> None:
    stream = io.StringIO()
    log = ImagesLog(stream)
    for done in range(0, 1001, 50):
        log(done, 1000)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10 and lines[-1].startswith("demo images: 1,000 of 1,000 made in") and "all there" in lines[-1]


def test_parsers_table_keeps_its_columns_in_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["parsers"]) == 0
    lines = capsys.readouterr().out.splitlines()
    # Each column starts at the same place on every line, whatever the length of a name or dataset
    # ("New College / City Centre", "robotcar_image_table").
    starts = {(line.index("sample "), re.search(r"deg +\S", line).end() - 1) for line in lines}  # type: ignore[union-attr]
    assert len(starts) == 1, lines
    assert any(line.startswith("robotcar_image_table ") for line in lines)


def test_match_help_names_query_and_ref_as_the_readme_does(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["match", "--help"])
    text = capsys.readouterr().out
    assert "QUERY REF [REF ...]" in text
    assert "the query traversal: its sampled poses are the queries" in text
    assert "the reference traversals" in text and "reference traversal (its sampled" not in text
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "`odoviz match QUERY REF... --out F`" in readme


@pytest.mark.parametrize("command", [["parse", "x.txt"], ["sample", "x.txt", "--every-m", "1", "--every-deg", "1"],
                                     ["match", "a.txt", "b.txt"], ["locations", "a.txt", "b.txt"]])
def test_out_into_a_missing_folder_is_refused(command: list[str], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "no" / "such" / "folder" / "out.json"
    with pytest.raises(SystemExit) as info:
        main([*command, "--out", str(out)])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "does not exist (create it first; nothing was written)" in err and str(out.parent) in err
    assert not (tmp_path / "no").exists()
