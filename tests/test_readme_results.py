"""The README's Results section is what benchmarks/readme.py renders from benchmarks/results/."""

from __future__ import annotations

from pathlib import Path

from benchmarks import readme

ROOT = Path(__file__).resolve().parents[1]


def test_readme_results_are_generated_from_the_committed_json(capsys) -> None:
    results, doc = ROOT / "benchmarks" / "results", ROOT / "README.md"
    code = readme.main(["--results", str(results), "--readme", str(doc), "--check"])
    assert code == 0, capsys.readouterr().out + " (run: python -m benchmarks.readme)"
    section = doc.read_text().split(readme.BEGIN)[1].split(readme.END)[0]
    for name in readme.load_payloads(results):
        assert f"### {readme.SECTIONS[name]}" in section
