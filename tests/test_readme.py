"""The README and docs/ pages: generated results tables are current, the README stays a short
product page, and no page points outside the repository or carries history."""
import pathlib
import re

import pytest

from experiments import report

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]

# Commit hashes: 7-40 hex digits with at least one letter and one digit (plain numbers and
# words such as "defaced" do not count).
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
OUTSIDE = re.compile(r"\.\./shared|\bSPEC\b|SPEC\.md|\bseeds/")
ISSUE = re.compile(r"\bissues? #?\d+", re.I)


def test_report_check_passes_on_the_repository():
    stale = report.check(ROOT)
    assert not stale, f"stale tables (run python -m experiments.report --write): {stale}"


def test_report_tables_are_all_used_and_known():
    used = {m.group(2) for p in PAGES for m in report.MARKER.finditer(p.read_text())}
    assert used <= set(report.TABLES)
    readme = {m.group(2) for m in report.MARKER.finditer(README.read_text())}
    assert {"localisation", "semantics", "chapter5", "road_layout"} <= readme


def test_report_check_names_a_stale_table(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("<!-- report:localisation -->\nold\n<!-- /report:localisation -->\n")
    assert report.check(tmp_path) == ["README.md: localisation"]
    report.write(tmp_path)
    assert report.check(tmp_path) == []


def test_table_commands_leave_out_only_the_folders_a_run_writes_to():
    m = {"command": "/w/.venv/bin/python -m experiments.static_intersection quick --out /tmp/s/r "
                    "--ckpt-root=/tmp/s/c --models RNN48 --outline 2"}
    assert report.command_of(m) == ("python -m experiments.static_intersection quick "
                                    "--models RNN48 --outline 2")


def test_report_survives_absent_curves_and_keys(monkeypatch):
    fake = {"command": "python -m experiments.moving_sensor",
            "curves": {"dataset1/GRU3_VO": {"f1_mean": [1.0, 0.5], "f1_std": [0.0, 0.1],
                                            "blanked": [False, True]},
                       "dataset1/last_observed_warped": {"f1_mean": [1.0, 0.4], "f1_std": [0.0, 0.2],
                                                         "blanked": [False, True]}},
            "tables": {}}
    monkeypatch.setattr(report, "load", lambda *a, **k: fake)
    text = report.moving_sensor()
    assert "last_observed_warped" in text and "GRU3_no_VO" not in text and "0.400" in text
    for name, build in report.TABLES.items():  # every table copes with a record lacking its keys
        monkeypatch.setattr(report, "load", lambda *a, **k: {"command": "x"})
        assert isinstance(build(), str), name
        monkeypatch.setattr(report, "load", lambda *a, **k: None)
        assert "missing" in build(), name


def test_readme_is_short():
    n = len(README.read_text().splitlines())
    assert n <= 160, f"README.md has {n} lines (limit 160: a product page of about 150)"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_no_outside_references_or_history(page):
    text = page.read_text()
    for pattern in (OUTSIDE, ISSUE, HASH):
        hits = [f"{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)}" for m in pattern.finditer(text)]
        assert not hits, f"{page.name}: {pattern.pattern} at lines {hits}"


def test_quick_start_has_exactly_two_commands():
    section = re.search(r"^## Quick start\n(.*?)(?=^## )", README.read_text(), re.S | re.M).group(1)
    blocks = re.findall(r"```(?:bash|sh|console)?\n(.*?)```", section, re.S)
    commands = [line for b in blocks for line in b.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert len(commands) == 2, commands
