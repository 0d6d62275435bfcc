"""bench_refine's variants: schedule changes for every method, or scoped to one with NAME@METHOD."""
import importlib.util
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))  # its own helpers (_report)
    try:
        spec = importlib.util.spec_from_file_location("bench_refine", os.path.join(ROOT, "benchmarks", "bench_refine.py"))
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(os.path.join(ROOT, "benchmarks"))
    return module


def test_scoped_variants_run_for_their_method_only(bench):
    methods = ["small-synth", "runs/v2/last.pth", "dis"]
    variants = bench.parse_variants("base=;c128@last.pth=crop_size:128x96;v3@small-synth=num_views:3")
    runs = bench.variant_runs(methods, variants)
    assert runs["dis"] == [("base", {})]
    assert runs["runs/v2/last.pth"] == [("base", {}), ("c128", {"crop_size": (128, 96)})]
    assert runs["small-synth"] == [("base", {}), ("v3", {"num_views": 3})]
    # the full spec as given in --methods matches too
    assert bench.variant_runs(methods, bench.parse_variants("a@runs/v2/last.pth=;b@small-synth=;c@dis="))["dis"] == [("c", {})]


@pytest.mark.parametrize("spec, match", [("a@small-synth=;b@dis=", "no variant runs for method"),
                                         ("a=;b@v3.pth=num_views:3", "names method 'v3.pth'")])
def test_bad_scopes_are_named_before_any_run(bench, spec, match):
    with pytest.raises(SystemExit, match=match):
        bench.variant_runs(["small-synth", "runs/v2/last.pth", "dis"], bench.parse_variants(spec))
