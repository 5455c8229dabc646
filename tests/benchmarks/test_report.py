"""`benchmarks/report.py`: RESULTS.md is what the committed JSONs render to, and --check catches a stale one."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
REPORT = ROOT / "benchmarks" / "report.py"
RESULTS = ROOT / "benchmarks" / "results"


def report(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPORT), *args], capture_output=True, text=True, timeout=60,
                          check=False)


@pytest.fixture
def copy(tmp_path: Path) -> tuple[Path, Path]:
    """The committed results and a RESULTS.md rendered from them, in a tmp dir."""
    results = tmp_path / "results"
    shutil.copytree(RESULTS, results)
    out = tmp_path / "RESULTS.md"
    assert report("--results", str(results), "--out", str(out)).returncode == 0
    return results, out


def test_committed_results_md_is_current() -> None:
    r = report("--check")
    assert r.returncode == 0, r.stdout + r.stderr


def test_results_hold_at_most_40_files() -> None:
    assert len([p for p in RESULTS.iterdir() if p.is_file()]) <= 40


def test_every_table_row_has_device_date_and_baseline_columns() -> None:
    text = (ROOT / "benchmarks" / "RESULTS.md").read_text()
    heads = [line for line in text.splitlines() if line.startswith("| device | date |")]
    assert heads and all("| baseline (same run) | command |" in h for h in heads)


def test_check_fails_when_a_number_changes(copy: tuple[Path, Path]) -> None:
    results, out = copy
    assert report("--results", str(results), "--out", str(out), "--check").returncode == 0
    path = results / "buffer_throughput_cpu.json"
    doc = json.loads(path.read_text())
    doc["ours_per_s"] *= 2
    path.write_text(json.dumps(doc, indent=2))
    r = report("--results", str(results), "--out", str(out), "--check")
    assert r.returncode == 1
    assert "out of date" in r.stdout and len(r.stdout.strip().splitlines()) == 1


def test_check_fails_when_results_md_is_edited_or_missing(copy: tuple[Path, Path]) -> None:
    results, out = copy
    out.write_text(out.read_text().replace("| baseline |", "| baseline* |", 1))
    assert report("--results", str(results), "--out", str(out), "--check").returncode == 1
    out.unlink()
    assert report("--results", str(results), "--out", str(out), "--check").returncode == 1


def test_check_fails_with_more_than_40_files(copy: tuple[Path, Path]) -> None:
    results, out = copy
    for i in range(37):
        (results / f"extra_{i}.json").write_text(json.dumps({"benchmark": "extra", "figure": i}))
    r = report("--results", str(results), "--out", str(out), "--check")
    assert r.returncode == 1 and "at most 40" in r.stdout


def test_output_is_deterministic_and_embeds_named_figures(copy: tuple[Path, Path]) -> None:
    results, out = copy
    first = out.read_text()
    assert report("--results", str(results), "--out", str(out)).returncode == 0
    assert out.read_text() == first
    for path in results.glob("*.json"):
        for name in json.loads(path.read_text()).get("figures", []):
            assert f"![{name}](results/{name})" in first
