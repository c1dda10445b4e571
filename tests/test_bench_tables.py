"""README's benchmark tables are exactly what bench/readme_tables.py renders from bench/results."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_readme_quotes_the_saved_benchmark_results(capsys, monkeypatch):
    path = ROOT / "bench" / "readme_tables.py"
    spec = importlib.util.spec_from_file_location("readme_tables", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(sys, "argv", ["readme_tables.py"])
    module.main()
    rendered = capsys.readouterr().out
    assert "no results file" not in rendered
    rows = [line for line in rendered.splitlines() if line.startswith("| ")
            and not line.startswith("|---")]
    assert len(rows) > 20
    readme = (ROOT / "README.md").read_text()
    missing = [row for row in rows if row not in readme]
    assert not missing, f"README.md lacks {len(missing)} rendered rows, e.g. {missing[:2]}"
    sources = [line for line in rendered.splitlines() if line.startswith("Source: ")]
    assert sources and all(line in readme for line in sources)
