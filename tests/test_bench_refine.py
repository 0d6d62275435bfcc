"""bench_refine's variants: schedule changes for every method, or scoped to one with NAME@METHOD."""

import pytest
from conftest import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_refine")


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
