"""benchmarks/README.md's tables are what benchmarks/tables.py makes of the current version's JSON,
and every result file there matches the schema."""
import fnmatch
import glob
import json
import os

import pytest
from conftest import load_benchmark

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def tables():
    return load_benchmark("tables")


def test_results_are_kept_for_the_package_version(tables):
    import cir

    assert tables.package_version() == cir.__version__
    assert os.path.isdir(tables.RESULTS), f"no results for version {cir.__version__}: {tables.RESULTS}"


def test_every_result_file_matches_a_schema(tables):
    paths = glob.glob(os.path.join(tables.RESULTS, "**", "*.json"), recursive=True)
    assert paths
    for path in paths:
        name = os.path.relpath(path, tables.RESULTS)
        patterns = [p for p in tables.SCHEMA if fnmatch.fnmatch(name, p)]
        assert patterns, f"{name}: no schema names this file (refine_*, estimate_*, levers/*)"
        with open(path) as f:
            tables.check_result(name, json.load(f), tables.SCHEMA[patterns[0]])


def test_the_readme_tables_match_their_json(tables):
    with open(tables.README) as f:
        text = f.read()
    assert tables.render(text) == text, "run python benchmarks/tables.py"
    for name in tables.TABLES:
        body = text.split(f"<!-- table:{name} -->\n")[1].split(f"<!-- /table:{name} -->")[0]
        assert body.count("\n") >= 2, f"table {name} has no rows"


def test_a_result_that_breaks_the_schema_is_named(tables, tmp_path, monkeypatch):
    monkeypatch.setattr(tables, "RESULTS", str(tmp_path))
    good = json.load(open(glob.glob(os.path.join(ROOT, "benchmarks", "results", "*", "refine_*.json"))[0]))
    (tmp_path / "refine_x.json").write_text(json.dumps({"rows": [{"method": "dis"}]}))
    with pytest.raises(ValueError, match="refine_x.json: expected a 'command'"):
        tables.refine_table()
    (tmp_path / "refine_x.json").write_text(json.dumps(dict(good, rows=[{"method": "dis"}])))
    with pytest.raises(ValueError, match=r"refine_x.json: rows\[0\] lacks"):
        tables.refine_table()
    bad = dict(good["rows"][0], ar_after="0.8")
    (tmp_path / "refine_x.json").write_text(json.dumps(dict(good, rows=[bad])))
    with pytest.raises(ValueError, match=r"rows\[0\]\['ar_after'\] = '0.8' is not int or float"):
        tables.refine_table()
    (tmp_path / "refine_x.json").write_text(json.dumps(dict(good, rows=[])))
    with pytest.raises(ValueError, match="'rows' is empty"):
        tables.refine_table()


def test_a_row_schedule_names_its_early_crops(tables):
    config = {"outer_loops": 3, "inner_loops": 10, "views": [3, 3, 7], "crop_size": [160, 120], "skip_mm": 3}
    assert tables.schedule_text(config) == "3 x 10, 3/3/7 views, 160x120, skip 3 mm"
    config["early_crop_size"] = [128, 96]
    assert tables.schedule_text(config) == "3 x 10, 3/3/7 views, 128x96 then 160x120, skip 3 mm"
