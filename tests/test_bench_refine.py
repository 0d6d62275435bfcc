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


def test_report_takes_its_name_and_keeps_per_object_recall(bench, tmp_path_factory, monkeypatch, one_torch_thread,
                                                           capsys):
    ds = synth_dataset(tmp_path_factory, "bench_refine_tiny", images=1, seed=5)
    out = tmp_path_factory.mktemp("bench_refine_out")
    monkeypatch.setattr("sys.argv", ["bench_refine.py", "--data", ds.root, "--methods", "dis", "--modes", "rgbd",
                                     "--presets", "fast", "--out", str(out), "--name", "tiny"])
    bench.main()
    result = json.loads((out / "tiny.json").read_text())
    assert not (out / "bench_refine.json").exists()
    # the set's size as the folder holds it, not --scenes / --images' defaults for a generated one
    assert (result["dataset"]["scenes"], result["dataset"]["images_per_scene"]) == (1, 1)
    assert result["dataset"]["generated"] is False
    (row,) = result["rows"]
    per_object = row["ar_per_object_after"]
    with open(os.path.join(ds.root, "test_targets_bop19.json")) as fh:
        targets = json.load(fh)
    assert set(per_object) == {str(t["obj_id"]) for t in targets}
    assert all(0.0 <= v <= 1.0 for v in per_object.values())
    # one image: one instance per object, so the instances' recall is the mean of the objects'
    assert all(t["inst_count"] == 1 for t in targets)
    assert abs(sum(per_object.values()) / len(per_object) - row["ar_after"]) < 1e-9
    # and every instance's errors, counted once in the visibility buckets
    assert sorted(i["obj_id"] for i in row["instances"]) == sorted(t["obj_id"] for t in targets)
    assert sum(v["instances"] for v in row["good_by_visibility"].values()) == len(targets)
    # and each target's share of the AR, which compare_ar.py pairs with another run's
    assert abs(sum(t["found"] for t in row["targets"]) / sum(t["instances"] for t in row["targets"])
               - row["ar_after"]) < 1e-9
    compare = load_benchmark("compare_ar")
    assert compare.main([str(out / "tiny.json"), str(out / "tiny.json") + ":dis:base"]) == 0
    assert "B - A +0.000" in capsys.readouterr().out
    worse = dict(result, rows=[dict(row, targets=[dict(t, found=0.0) for t in row["targets"]])])
    (out / "worse.json").write_text(json.dumps(worse))
    compare.main([str(out / "tiny.json"), str(out / "worse.json")])
    assert f"B - A {-row['ar_after']:+.3f}" in capsys.readouterr().out
    (out / "old.json").write_text(json.dumps(dict(result, rows=[{k: v for k, v in row.items() if k != "targets"}])))
    with pytest.raises(SystemExit, match="no per-target scores"):
        compare.main([str(out / "tiny.json"), str(out / "old.json")])
    with pytest.raises(SystemExit, match=r"matches 0 rgbd rows .*dis:base"):
        compare.main([str(out / "tiny.json") + ":small-synth", str(out / "tiny.json")])


def test_instance_errors_pair_each_estimate_with_its_instance(bench, tmp_path_factory):
    import numpy as np

    import cir
    from cir.data.perturb import perturbed_ground_truth
    from cir.data.results import PoseEstimate

    ds = synth_dataset(tmp_path_factory, "bench_refine_instances", images=1, seed=5)
    objects = cir.Objects(ds.load_objects())
    init = perturbed_ground_truth(ds, seed=0)
    (image,) = list(ds.images(targets_only=True))
    shift = np.eye(4)
    shift[:3, 3] = [0.0, 0.004, 0.003]  # 5 mm in the object's frame
    refined = [PoseEstimate(e.scene_id, e.im_id, e.obj_id, inst.pose @ shift) for e, inst in zip(init, image.instances)]
    rows = bench.instance_errors(ds, init, refined, objects)
    assert [r["obj_id"] for r in rows] == [i.obj_id for i in image.instances]
    assert [r["visib_fract"] for r in rows] == [i.visib_fract for i in image.instances]
    for r in rows:
        assert r["rot_deg_after"] < 1e-4 and abs(r["trans_mm_after"] - 5.0) < 1e-6
        assert r["rot_deg_before"] > 0.1  # the perturbation, measured against its own instance
    summary = bench.by_visibility(rows)
    assert sum(v["instances"] for v in summary.values()) == len(rows)
    assert all(v["good_after"] == 1.0 for v in summary.values() if v["instances"])
    # pairs out of order are named, a skipped row leaves its image out
    if len({e.obj_id for e in init}) > 1:
        with pytest.raises(ValueError, match="same order"):
            bench.instance_errors(ds, init, refined[::-1], objects)
    assert bench.instance_errors(ds, init, refined[1:], objects) == []


def test_pose_error_forgives_a_symmetry(tmp_path_factory):
    import numpy as np

    import cir
    from cir.geometry.symmetry import axis_angle_matrix

    instances = load_benchmark("_instances")

    ds = synth_dataset(tmp_path_factory, "bench_refine_instances", images=1, seed=5)
    objects = cir.Objects(ds.load_objects())
    obj = next(o for o in ds.obj_ids if len(objects[o].symmetries) > 1)
    gt = np.eye(4)
    gt[:3, 3] = [0.1, 0.0, 0.8]
    S = objects[obj].symmetries[1]
    rot, trans = instances.pose_error(gt @ S, gt, objects[obj].symmetries)
    assert rot < 1e-4 and trans < 1e-6
    turn = np.eye(4)
    turn[:3, :3] = axis_angle_matrix(np.radians(30), [1.0, 0.0, 0.0])
    rot, _ = instances.pose_error(gt @ turn, gt, np.eye(4)[None])
    assert abs(rot - 30.0) < 1e-6


@pytest.mark.parametrize("flag, value", [("--scenes", "2"), ("--images", "3")])
def test_a_size_the_reused_set_does_not_hold_is_refused(tmp_path_factory, flag, value):
    import argparse

    dataset = load_benchmark("_dataset")
    ds = synth_dataset(tmp_path_factory, "bench_refine_tiny", images=1, seed=5)
    ap = argparse.ArgumentParser()
    dataset.add_dataset_arguments(ap)
    with pytest.raises(SystemExit, match=f"{flag} {value}: the test set in .* holds 1"):
        dataset.open_test_set(ap.parse_args(["--data", ds.root, flag, value]))
    # the size it holds, given or not, is accepted
    for given in ([], ["--scenes", "1", "--images", "1"]):
        _, info = dataset.open_test_set(ap.parse_args(["--data", ds.root, *given]))
        assert (info["scenes"], info["images_per_scene"]) == (1, 1)
