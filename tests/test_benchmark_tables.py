"""benchmarks/README.md's tables are what benchmarks/tables.py makes of the JSON kept beside them."""
import importlib.util
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def tables():
    spec = importlib.util.spec_from_file_location("tables", os.path.join(ROOT, "benchmarks", "tables.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_tables_match_their_json(tables):
    with open(tables.README) as f:
        text = f.read()
    assert tables.render(text) == text, "run python benchmarks/tables.py"
    for name in tables.TABLES:
        body = text.split(f"<!-- table:{name} -->\n")[1].split(f"<!-- /table:{name} -->")[0]
        assert body.count("\n") >= 2, f"table {name} has no rows"


def test_a_result_without_its_command_or_rows_is_named(tables, tmp_path, monkeypatch):
    monkeypatch.setattr(tables, "FAST_PATH", str(tmp_path))
    (tmp_path / "refine_x.json").write_text(json.dumps({"rows": [{"method": "dis"}]}))
    with pytest.raises(ValueError, match="refine_x.json: expected a 'command'"):
        tables.refine_table()
    (tmp_path / "refine_x.json").write_text(json.dumps({"command": "c", "rows": [{"method": "dis"}]}))
    with pytest.raises(ValueError, match=r"refine_x.json: rows\[0\] lacks"):
        tables.refine_table()
