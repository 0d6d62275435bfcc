"""cir.io (atomic writes, output paths, interrupts, summary) and the readers' and checks' clean errors."""
import os
import signal

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from _fuzz import edits, mutate
from cir.data import results
from cir.data.results import HEADER, PoseEstimate, read_results, write_results
from cir.io import (EXIT_FAILED, EXIT_OK, EXIT_PARTIAL, Interrupts, OutputPathError, RunSummary, atomic_path,
                    atomic_write, check_output_dir, check_output_file)


def _pose(z=0.5):
    p = np.eye(4)
    p[2, 3] = z
    return p


def _estimates(n=3):
    return [PoseEstimate(1, i, 2, _pose(0.4 + 0.1 * i), 0.5, 1.25) for i in range(n)]


# --- atomic writes -----------------------------------------------------------------------------------------

def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "out.csv"
    path.write_text("old contents\n")
    with pytest.raises(RuntimeError):
        with atomic_write(path) as f:
            f.write("half of the new")
            raise RuntimeError("disk full")
    assert path.read_text() == "old contents\n"
    assert os.listdir(tmp_path) == ["out.csv"]  # no temporary file left behind


def test_write_results_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "res.csv"
    write_results(path, _estimates())
    before = path.read_bytes()
    # a failure in the middle of the write (an I/O error, a file-size limit) leaves the old file whole
    real = results.format_rows
    monkeypatch.setattr(results, "format_rows", lambda es: real(es)[:1] + [1 / 0])
    with pytest.raises(ZeroDivisionError):
        write_results(path, _estimates())
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["res.csv"]


def test_atomic_path_keeps_the_extension(tmp_path):
    with atomic_path(tmp_path / "a.png") as tmp:
        assert tmp.endswith(".png") and os.path.dirname(tmp) == str(tmp_path)
        open(tmp, "w").write("x")
    assert (tmp_path / "a.png").read_text() == "x"


# --- output paths ------------------------------------------------------------------------------------------

def test_output_file_checks(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputPathError, match="is a folder"):
        check_output_file(tmp_path)
    with pytest.raises(OutputPathError, match="is a file, not a folder"):
        check_output_file(tmp_path / "file" / "out.csv")
    with pytest.raises(OutputPathError, match="not writable"):
        check_output_file("/proc/cir-test/out.csv")  # not writable even for root
    assert check_output_file(tmp_path / "new" / "deeper" / "out.csv").endswith("out.csv")
    with pytest.raises(OutputPathError, match="is a file, not a folder"):
        check_output_dir(tmp_path / "file")
    with pytest.raises(OutputPathError, match="not writable"):
        check_output_dir("/proc/cir-test")
    check_output_dir(tmp_path / "viz")


# --- partial results ---------------------------------------------------------------------------------------

def test_partial_results_append_resume_and_finish(tmp_path):
    out = tmp_path / "out.csv"
    part = results.PartialResults(out)
    part.append(_estimates(2)[:1])
    part.close()
    # a crash in the middle of a line: resume drops it and keeps the finished rows
    with open(part.partial, "a") as f:
        f.write("1,7,2,0.5,1 0 0")
    resumed = results.PartialResults(out, resume=True)
    assert resumed.done == {(1, 0)}
    resumed.append(_estimates(2)[1:])
    resumed.finish()
    assert not os.path.exists(part.partial)
    assert [(e.scene_id, e.im_id) for e in read_results(out)] == [(1, 0), (1, 1)]


# --- the results CSV reader --------------------------------------------------------------------------------

def test_bom_before_the_header_is_accepted(tmp_path):
    path = tmp_path / "bom.csv"
    write_results(path, _estimates(2))
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert len(read_results(path)) == 2


def test_empty_results_file_says_no_rows(tmp_path):
    empty, header = tmp_path / "empty.csv", tmp_path / "header.csv"
    empty.write_text("")
    header.write_text(HEADER + "\n")
    for path in (empty, header):
        with pytest.raises(ValueError, match="no rows"):
            read_results(path)
    assert read_results(header, allow_empty=True) == []


def test_reader_errors_name_file_and_line(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_bytes(HEADER.encode() + b"\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 1e99999999999,1\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: not a number"):
        read_results(path)
    path.write_bytes(HEADER.encode() + b"\n\xff\xfe,\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: not UTF-8"):
        read_results(path)


def _valid_csv() -> bytes:
    lines = [HEADER, "1,0,2,0.5,1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0,10.5 -3.25 500.0,1.5",
             "1,1,3,0.9,0.0 -1.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0,0.0 0.0 800.0,-1"]
    return ("\n".join(lines) + "\n").encode()


def _check_reader(tmp_path, data: bytes):
    path = tmp_path / "fuzz.csv"
    path.write_bytes(data)
    try:
        out = read_results(path)
    except ValueError as err:  # the only error a file's contents may cause, and it names the file
        assert str(path) in str(err)
        assert "\n" not in str(err)
        return
    for e in out:
        assert e.pose.shape == (4, 4) and isinstance(e.obj_id, int)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400))
def test_fuzz_results_reader_random_bytes(tmp_path, data):
    _check_reader(tmp_path, data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=edits([b",", b" ", b"\n", b"\r", b"nan", b"inf", b"-", b"e999999999", b"\xef\xbb\xbf", b"1e-9999",
                      b"sNaN", b"9" * 30, b"_", b"\x00"]))
def test_fuzz_results_reader_mutations(tmp_path, changes):
    _check_reader(tmp_path, mutate(_valid_csv(), changes))


# --- summary and interrupts --------------------------------------------------------------------------------

def test_summary_exit_codes():
    assert RunSummary(done=2).exit_code() == EXIT_OK
    assert RunSummary(done=2, skipped=["x"]).exit_code() == EXIT_PARTIAL
    assert RunSummary(done=0).exit_code() == EXIT_FAILED
    lines = RunSummary(done=1, skipped=["scene 1 image 2: bad"], stalled=["obj 3"]).lines()
    assert lines[0] == "1 image(s) done, 1 skipped, 1 object(s) whose solver stalled"
    assert any("scene 1 image 2: bad" in line for line in lines)
    assert RunSummary(done=1).lines() == ["1 image(s) done, 0 skipped"]  # no stall flag: nothing said about it


def test_interrupt_waits_for_a_critical_block():
    done = []
    with Interrupts() as interrupts:
        with pytest.raises(KeyboardInterrupt):
            with interrupts.critical():
                os.kill(os.getpid(), signal.SIGTERM)  # SIGTERM, like SIGINT, becomes a KeyboardInterrupt
                done.append("finished the write")
    assert done == ["finished the write"]
    assert signal.getsignal(signal.SIGTERM) is not interrupts._handle  # restored


# --- poses, depth units, far objects -----------------------------------------------------------------------

K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
CUBE = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])


def test_pose_bottom_row_is_checked():
    from cir.refine.validate import pose_problem

    pose = _pose(0.5)
    assert pose_problem(pose, K, (240, 320), CUBE) is None
    pose[3] = [0, 0, 0, 2]
    assert "bottom row" in pose_problem(pose, K, (240, 320), CUBE)


def test_depth_in_wrong_units_is_found():
    from cir.refine.validate import depth_units_problem

    depth = np.full((240, 320), 0.5)
    assert depth_units_problem(depth, _pose(0.5), K, CUBE) is None
    assert "depth_scale" in depth_units_problem(depth * 0.1, _pose(0.5), K, CUBE)
    eight_bit = np.full((240, 320), 200 * 0.001)  # an 8-bit image saved as depth, read with depth_scale 1
    assert "units" in depth_units_problem(eight_bit, _pose(0.8), K, CUBE)


def test_depth_units_are_judged_per_image_not_per_object():
    from cir.refine.validate import depth_units_problem, image_depth_units_problem

    depth = np.full((240, 320), 0.5)
    near, far = _pose(0.5), _pose(0.5)
    far[0, 3] = 0.15
    # the second object (its box: x 251..319, y 65..175) is mostly hidden: 70% of its box sees 1.6 m
    depth[65:143, 240:] = 1.6
    assert depth_units_problem(depth, far, K, CUBE) is None  # not the whole box: not wrong units
    depth[65:176, 240:] = 1.6
    assert "units" in depth_units_problem(depth, far, K, CUBE)  # all of it: that object alone says so
    assert image_depth_units_problem(depth, [near, far], K, [CUBE, CUBE]) is None
    wrong = np.full((240, 320), 0.05)
    assert "depth_scale" in image_depth_units_problem(wrong, [near, far], K, [CUBE, CUBE])
    # one object agrees: the image's units are right, the other object is just off
    mixed = wrong.copy()
    mixed[:, :150] = 0.5
    assert image_depth_units_problem(mixed, [_pose(0.5), far], K, [CUBE, CUBE]) is None


def test_refiner_refuses_depth_in_wrong_units_unless_told(tiny_objects):
    import cir

    rgb = np.full((240, 320, 3), 128, np.uint8)
    depth = np.full((240, 320), 0.05)  # metres x 0.1
    ref = cir.Refiner(model="dis", preset="fast", objects=tiny_objects)
    with pytest.raises(ValueError, match="depth_scale"):
        ref.refine(rgb, depth, K, [1], _pose(0.5)[None])
    with pytest.raises(ValueError, match="bottom row"):
        bad = _pose(0.5)
        bad[3, 0] = 1
        ref.refine(rgb, None, K, [1], bad[None])
    ref.refine(rgb, depth, K, [1], _pose(0.5)[None], check_depth=False)


def test_far_object_warning():
    from cir.refine.validate import far_object_warning

    assert far_object_warning(_pose(0.5), 0.1) is None
    assert "times its diameter" in far_object_warning(_pose(15.0), 0.1)


@pytest.fixture(scope="module")
def tiny_objects():
    import trimesh

    from cir.data.objects import Objects

    return Objects.from_meshes({1: trimesh.creation.box((0.1, 0.1, 0.1))}, n_points=200)


# --- weight files and training options ---------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["text", "empty", "truncated"])
def test_bad_weight_files_get_one_line(tmp_path, kind):
    from cir.model.checkpoint import load_network, read_weights_file

    path = tmp_path / f"{kind}.pth"
    if kind == "text":
        path.write_text("these are not weights\n")
    elif kind == "empty":
        path.write_bytes(b"")
    else:
        torch.save({"state_dict": {"w": torch.zeros(1000)}}, path)
        path.write_bytes(path.read_bytes()[:300])
    expected = {"text": "text file", "empty": "empty", "truncated": "truncated"}[kind]
    for load in (read_weights_file, load_network):
        with pytest.raises(ValueError, match=expected) as err:
            load(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_too_small_crop_is_refused_up_front():
    from cir.train.trainer import TrainerConfig

    with pytest.raises(ValueError, match="too small.*at least 64x64"):
        TrainerConfig(dataset="nowhere", out="x", crop_width=64, crop_height=48).validate()
    TrainerConfig(dataset="nowhere", out="x", crop_width=96, crop_height=64).validate()
