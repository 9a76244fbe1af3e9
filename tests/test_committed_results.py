"""The committed full-scale results (``docs/results/``): each report is complete, and every figure says which
figure of the paper it corresponds to (or that it has none) and what its error bars are."""

import re
from pathlib import Path

import pytest

from psirl.analysis.staging import read_provenance

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
REPORTS = sorted(RESULTS.glob("*/report.md"))
FIGURE = re.compile(r"!\[(?P<caption>[^\]]*)\]\((?P<path>[^)]+)\)")
#: How a caption names the paper's figure, or says there is none.
PAPER = re.compile(r"paper Fig\. \d|no counterpart in the paper|[Tt]he paper has no|SIRL paper has no")
#: How a caption states its error bars (or why a figure has none).
ERRORS = re.compile(r"error bars|±1 s\.e\.|s\.e\. over|no error bars|bands")


def test_there_are_committed_reports():
    assert len(REPORTS) >= 5


@pytest.mark.parametrize("report", REPORTS, ids=lambda p: p.parent.name)
def test_every_figure_names_the_papers_figure_and_its_error_bars(report):
    figures = FIGURE.findall(report.read_text())
    assert figures, f"{report} has no figure"
    for caption, path in figures:
        assert PAPER.search(caption), f"{report}: caption of {path} names no paper figure: {caption!r}"
        assert ERRORS.search(caption), f"{report}: caption of {path} states no error bars: {caption!r}"
        assert (report.parent / path).is_file(), f"{report}: figure {path} is not committed"


@pytest.mark.parametrize("report", REPORTS, ids=lambda p: p.parent.name)
def test_every_report_records_its_command_commit_machine_and_wall_time(report):
    rows = read_provenance(report)
    for key in ("command", "psirl", "machine", "wall time"):
        assert rows.get(key), f"{report} has no {key!r} in its Provenance: {sorted(rows)}"
    assert (report.parent / "summary.json").is_file()
    assert not list(report.parent.rglob("*.nc")), f"{report.parent} holds netCDF fits"


#: Absolute paths of the machines that make the runs; a committed file must name none.
MACHINE_PATHS = re.compile(r"(?<![\w.])/(?:work|tmp|home|root)/")


def test_no_committed_result_names_a_path_of_the_machine_that_wrote_it():
    found = []
    for path in sorted(RESULTS.rglob("*")):
        if path.suffix in (".md", ".html", ".json"):
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if MACHINE_PATHS.search(line):
                    found.append(f"{path.relative_to(RESULTS)}:{n}")
    assert not found, f"machine paths in {found[:5]} ({len(found)} lines)"
    assert MACHINE_PATHS.search("--out /work/runs/out/gym") and not MACHINE_PATHS.search("--out out/gym")


def test_provenance_writes_paths_inside_the_working_directory_relative(tmp_path):
    from psirl.analysis.staging import portable_argument

    assert portable_argument(str(tmp_path / "out" / "gym"), tmp_path) == "out/gym"
    merged = f"{tmp_path / 'a'},{tmp_path / 'b'}"
    assert portable_argument(merged, tmp_path) == "a,b"
    assert portable_argument(f"--out={tmp_path / 'r'}", tmp_path) == "--out=r"
    assert portable_argument("--full", tmp_path) == "--full" and portable_argument("out/x", tmp_path) == "out/x"
    assert portable_argument("/elsewhere/x", tmp_path) == "/elsewhere/x"  # outside: as given (the test above flags it)
