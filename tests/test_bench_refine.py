"""bench_refine's variants: schedule changes for every method, or scoped to one with NAME@METHOD."""

import json
import os

import pytest
from conftest import load_benchmark, synth_dataset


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


def test_report_takes_its_name_and_keeps_per_object_recall(bench, tmp_path_factory, monkeypatch, one_torch_thread):
    ds = synth_dataset(tmp_path_factory, "bench_refine_tiny", images=1, seed=5)
    out = tmp_path_factory.mktemp("bench_refine_out")
    monkeypatch.setattr("sys.argv", ["bench_refine.py", "--data", ds.root, "--methods", "dis", "--modes", "rgbd",
                                     "--presets", "fast", "--out", str(out), "--name", "tiny"])
    bench.main()
    result = json.loads((out / "tiny.json").read_text())
    assert not (out / "bench_refine.json").exists()
    (row,) = result["rows"]
    per_object = row["ar_per_object_after"]
    with open(os.path.join(ds.root, "test_targets_bop19.json")) as fh:
        targets = json.load(fh)
    assert set(per_object) == {str(t["obj_id"]) for t in targets}
    assert all(0.0 <= v <= 1.0 for v in per_object.values())
    # one image: one instance per object, so the instances' recall is the mean of the objects'
    assert all(t["inst_count"] == 1 for t in targets)
    assert abs(sum(per_object.values()) / len(per_object) - row["ar_after"]) < 1e-9
