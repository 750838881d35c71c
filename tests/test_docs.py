"""The documentation cannot drift from the data: the generated tables equal what the result JSONs
give, the README stays a front door (size, quick start = what CI runs), and no dated narration
creeps back into the code."""
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import report  # noqa: E402


def test_report_check_passes_on_the_committed_docs():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "report.py"), "--check"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_report_check_fails_on_an_edited_table(tmp_path, monkeypatch):
    doc = tmp_path / "doc.md"
    text = "intro\n<!-- report:vs_lammps -->\n" + report.vs_lammps() + "\n<!-- /report -->\nend\n"
    doc.write_text(text)
    monkeypatch.setattr(report, "DOCS", [doc])
    monkeypatch.setattr(report, "ROOT", tmp_path)
    assert report.update(check=True) == 0
    doc.write_text(text.replace("×", "x", 1))            # a hand edit of a generated figure
    assert report.update(check=True) == 1
    assert report.update(check=False) == 0                  # the rewrite restores it
    assert doc.read_text() == text


def test_report_names_a_missing_results_file(tmp_path, monkeypatch, capsys):
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- report:vs_lammps -->\nold\n<!-- /report -->\n")
    monkeypatch.setattr(report, "DOCS", [doc])
    monkeypatch.setattr(report, "ROOT", tmp_path)
    monkeypatch.setattr(report, "RESULTS", tmp_path / "none")
    assert report.update(check=False) == 1
    assert "vs_lammps_recompute.json" in capsys.readouterr().err
    assert doc.read_text() == "<!-- report:vs_lammps -->\nold\n<!-- /report -->\n"   # not emptied


def test_every_marker_names_a_table_and_every_table_is_used():
    used = set()
    for path in report.DOCS:
        used |= set(re.findall(r"<!-- report:([a-z0-9_]+) -->", path.read_text()))
    assert used <= set(report.TABLES), used - set(report.TABLES)
    assert set(report.TABLES) <= used, set(report.TABLES) - used


def test_readme_is_small_and_its_quick_start_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.encode()) < 15_000
    block = re.search(r"## Quick start\n\n```bash\n(.*?)```", readme, re.S).group(1).splitlines()
    ci = [l for l in (ROOT / ".ci" / "run").read_text().splitlines()
          if l and not l.startswith(("#", "set ", "cd ", "rm "))]
    assert block == ci


def test_no_dates_or_commit_hashes_in_the_docs_and_code():
    dated = re.compile(r"20[0-9]{2}-[0-9]{2}-[0-9]{2}|\b[0-9]{1,2} Dec\b")
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md", *(ROOT / "docs").glob("*.md"),
             *(ROOT / "jsph").rglob("*.py")]
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in files
            for i, line in enumerate(p.read_text().splitlines(), 1) if dated.search(line)]
    assert not hits, hits
    commit = re.compile(r"\bcommit [0-9a-f]{7,40}\b")
    docs = [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]
    assert not [p.name for p in docs if commit.search(p.read_text())]
