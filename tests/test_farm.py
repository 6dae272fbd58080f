"""The farm (subedit.farm, ``subedit farm``): real Dask clusters of worker processes rendering a small
animated shot, compared pixel for pixel with a serial ``subedit render`` (the renderer is
deterministic: the same kernels on the same inputs), worker loss, failures, resume, the OpenJD export
run by ``openjd run``, a scheduler and worker started with Dask's own CLI, and ``farm fit``.

One 2-worker LocalCluster serves most tests (``--scheduler``); one test lets the command start its own.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from subedit import capture
from subedit.errors import InputError
from subedit.farm import cluster as farm_cluster
from subedit.farm import jobs, keys, openjd
from subedit.io import atomic, textures
from subedit.model import analytic
from subedit.testing import scenes
from subedit.usd import stage_io
from subedit_tools.main import main

from .conftest import texture_file

FRAMES = "1:6"
RES = ["--resolution", "32x32"]
BIN = Path(sys.executable).parent


def subedit(*args) -> tuple[int, str, str]:
    """``subedit ARGS`` in this process: exit code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def pixels(path) -> np.ndarray:
    return textures.read_exr(path)[0]


def temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if ".tmp" in p.name]


@pytest.fixture(scope="module")
def dask_cluster():
    """Two worker processes of one thread each, shared by the tests; the client to watch and kill them."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR) as local, Client(local) as client:
        yield local.scheduler_address, client


@pytest.fixture(scope="module")
def shot_dir(tmp_path_factory) -> Path:
    """Frames 1-6: a turning key light; the dome's texture switches to dome_b.exr at frame 5."""
    folder = tmp_path_factory.mktemp("shot")
    scenes.animated_shot(folder, (1, 6), count=40, dome_switch=5)
    return folder


@pytest.fixture(scope="module")
def serial(shot_dir, tmp_path_factory) -> dict[int, np.ndarray]:
    """The frames of a serial ``subedit render``."""
    out = tmp_path_factory.mktemp("serial")
    code, _, err = subedit("render", shot_dir / "shot.usda", "-o", out / "s.####.exr", "--frames", FRAMES, *RES)
    assert code == 0, err
    return {f: pixels(out / f"s.{f:04d}.exr") for f in range(1, 7)}


@pytest.fixture
def shot(shot_dir, tmp_path) -> Path:
    """A private copy of the shot (tests change its textures)."""
    shutil.copytree(shot_dir, tmp_path / "shot")
    return tmp_path / "shot" / "shot.usda"


def _farm_json(*args) -> tuple[int, dict, str]:
    code, out, err = subedit("farm", "render", *args, "--json")
    return code, json.loads(out) if out.strip() else {}, err


# --------------------------------------------------------------------------------- the cluster
def test_local_cluster_of_two_workers_renders_the_serial_frames(shot, serial, tmp_path):
    out = tmp_path / "out"
    code, record, err = _farm_json(shot, "-o", out / "s.####.exr", "-o", out / "s.####.png", "--frames", FRAMES,
                                   *RES, "--workers", "2")
    assert code == 0, err
    assert record["rendered"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert record["skipped"] == [] and record["failed"] == [] and record["retries"] == 0
    assert sorted(f for frames in record["workers"].values() for f in frames) == record["rendered"]
    for f in range(1, 7):
        np.testing.assert_array_equal(pixels(out / f"s.{f:04d}.exr"), serial[f])
        assert (out / f"s.{f:04d}.png").is_file()
    first = record["frames"][0]
    assert {"open", "scene", "materials", "setup", "irradiance", "scatter", "camera", "write", "total"} <= \
        set(first["seconds"])
    assert first["seconds"]["written"] > 0  # the write itself, behind the next frame's render
    assert first["worker"] in record["workers"]
    # Each output carries its frame's render key, and frames differ (the key light turns).
    found = {keys.output_key(out / f"s.{f:04d}.exr") for f in range(1, 7)}
    assert len(found) == 6 and None not in found
    assert keys.output_key(out / "s.0001.png") == keys.output_key(out / "s.0001.exr")
    assert temporaries(out) == []


def test_a_chunk_whose_frame_cannot_be_written_reports_it_and_writes_the_others(shot, serial, tmp_path):
    """A worker's chunk writes behind its render (io.frame_writer, going on after a failure): the frame
    whose folder is a file fails with the write's one-line error and nothing of it published; the frames
    either side are written, each the serial render's, and every result comes back in frame order."""
    from subedit.farm import tasks
    from subedit.render.shot import RenderOptions

    (tmp_path / "blocked").write_text("a file where the frame's folder should be")
    outputs = [tmp_path / "out" / "c.0001.exr", tmp_path / "blocked" / "c.0002.exr", tmp_path / "out" / "c.0003.exr"]
    job = tasks.RenderJob(stage=str(shot), options=RenderOptions(resolution=(32, 32)), stage_key="k", sequence=True)
    work = [tasks.FrameWork(float(f), (str(p),), f"key{f}") for f, p in zip((1, 2, 3), outputs, strict=True)]
    results = tasks.render_chunk(job, work)
    assert [r.frame for r in results] == [1.0, 2.0, 3.0]
    assert results[1].outputs == [] and "c.0002.exr: cannot write rendered frame" in results[1].error
    for k in (0, 2):
        assert results[k].error is None and results[k].outputs == [str(outputs[k])]
        assert results[k].seconds["written"] > 0
        np.testing.assert_array_equal(pixels(outputs[k]), serial[k + 1])
    assert temporaries(tmp_path / "out") == []


def test_a_worker_killed_mid_job_loses_no_frame(dask_cluster, shot, serial, tmp_path):
    address, client = dask_cluster
    out = tmp_path / "out"
    pids = client.run(os.getpid)
    job = subprocess.Popen([sys.executable, "-m", "subedit_tools.main", "farm", "render", str(shot), "-o",
                            str(out / "s.####.exr"), "--frames", FRAMES, *RES, "--scheduler", address, "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and job.poll() is None and time.monotonic() < deadline:
        busy = [w for w, tasks in client.processing().items() if tasks and w in pids]
        if busy and any(out.glob("s.*.exr")):  # mid-job: a frame is written, the victim has one in hand
            os.kill(pids[busy[0]], signal.SIGKILL)
            killed = busy[0]
            # Read after the kill: every frame the victim finished is on disk by now.
            before = {float(p.name.split(".")[1]) for p in out.glob("s.*.exr")}
        time.sleep(0.02)
    stdout, stderr = job.communicate(timeout=180)
    assert killed is not None, "the job ended before a worker could be killed"
    assert job.returncode == 0, stderr
    record = json.loads(stdout)
    assert record["rendered"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] and record["failed"] == []
    # The dead worker is credited only with frames on disk when it died: what it had in hand was
    # rendered elsewhere (it may have finished a frame of its own first).
    assert set(record["workers"].get(killed, [])) <= before
    for f in range(1, 7):
        np.testing.assert_array_equal(pixels(out / f"s.{f:04d}.exr"), serial[f])
    assert temporaries(out) == []
    client.wait_for_workers(2, timeout=60)  # the nanny restarts the worker for the next tests


def test_ctrl_c_stops_the_job_and_resume_renders_only_the_missing_frames(dask_cluster, shot, tmp_path):
    """Ctrl-C (SIGINT to the command's process group, as a terminal sends it) to a job on its own
    LocalCluster, once a frame is written: exit 130 and one line, no partial or temporary file, every
    frame on disk whole (both outputs, its key); ``--resume`` then renders exactly the others."""
    out = tmp_path / "out"
    frames = [1.0 + 0.5 * i for i in range(11)]  # 1:6x0.5: enough frames to be interrupted mid-job
    command = [sys.executable, "-m", "subedit_tools.main", "farm", "render", str(shot),
               "-o", str(out / "s.####.##.exr"), "-o", str(out / "s.####.##.png"), "--frames", "1:6x0.5", *RES,
               "--workers", "2", "--json"]
    job = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    deadline = time.monotonic() + 120
    while job.poll() is None and not any(out.glob("s.*.exr")) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert job.poll() is None, "the job ended before it could be interrupted"
    os.killpg(job.pid, signal.SIGINT)
    stdout, stderr = job.communicate(timeout=120)
    assert job.returncode == 130, stderr
    assert stderr.strip().splitlines() == ["subedit farm: interrupted"]  # one line: no traceback, no warning
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [jobs.LOCK_NAME]
    names = {f: [out / f"s.{f:07.2f}.{ext}" for ext in ("exr", "png")] for f in frames}
    done = [f for f in frames if all(p.exists() for p in names[f])]
    assert done and len(done) < len(frames)
    assert all(keys.output_key(p) is not None for f in done for p in names[f])
    code, record, err = _farm_json(shot, "-o", out / "s.####.##.exr", "-o", out / "s.####.##.png", "--frames",
                                   "1:6x0.5", *RES, "--scheduler", dask_cluster[0], "--resume")
    assert code == 0, err
    assert record["skipped"] == done and record["rendered"] == [f for f in frames if f not in done]


def test_failed_frames_are_retried_reported_and_exit_1(dask_cluster, shot, serial, tmp_path):
    (shot.parent / "dome_b.exr").unlink()  # frames 5 and 6 name it
    out = tmp_path / "out"
    code, record, err = _farm_json(shot, "-o", out / "s.####.exr", "--frames", FRAMES, *RES, "--scheduler",
                                   dask_cluster[0], "--chunk", "4", "--retries", "1")
    assert code == 1
    assert record["rendered"] == [1.0, 2.0, 3.0, 4.0]
    assert [f["frame"] for f in record["failed"]] == [5.0, 6.0]
    assert all("dome_b.exr" in f["error"] and "cannot read light texture" in f["error"] for f in record["failed"])
    assert record["retries"] == 2  # each failed frame tried once more
    assert "frame 5 failed: " in err and "frame 6 failed: " in err
    for f in range(1, 5):
        np.testing.assert_array_equal(pixels(out / f"s.{f:04d}.exr"), serial[f])
    assert not (out / "s.0005.exr").exists() and temporaries(out) == []


def test_resume_renders_nothing_when_done_and_exactly_the_changed_frames(dask_cluster, shot, tmp_path):
    out = tmp_path / "out"
    args = [shot, "-o", out / "s.####.exr", "--frames", FRAMES, *RES, "--scheduler", dask_cluster[0]]
    code, first, err = _farm_json(*args)
    assert code == 0, err
    assert first["rendered"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    code, again, _ = _farm_json(*args, "--resume")
    assert code == 0 and again["rendered"] == [] and again["skipped"] == first["rendered"]
    # Frames 5 and 6 see dome_b.exr; frame 2's output is gone; an unreadable frame 3 is rendered again.
    dome = textures.read_rgb(shot.parent / "dome_b.exr")
    textures.write_rgb(shot.parent / "dome_b.exr", dome * 1.5)
    (out / "s.0002.exr").unlink()
    (out / "s.0003.exr").write_bytes(b"not an image")
    code, changed, err = _farm_json(*args, "--resume")
    assert code == 0, err
    assert changed["rendered"] == [2.0, 3.0, 5.0, 6.0] and changed["skipped"] == [1.0, 4.0]
    # A different option is a different key: every frame again.
    code, other, _ = _farm_json(*args, "--resume", "--dome-samples", "64")
    assert code == 0 and other["rendered"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    code, other, _ = _farm_json(*args, "--resume", "--dome-samples", "64", "--compression", "piz")
    assert code == 0 and other["rendered"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]  # the files differ, so does the key
    assert {oiio.ImageInput.open(str(p)).spec().getattribute("compression") for p in out.glob("s.*.exr")} == {"piz"}


def test_dask_cli_scheduler_and_worker_serve_the_job(shot, serial, tmp_path):
    info = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__LOGGING__DISTRIBUTED": "error"}
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(info)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline, address = time.monotonic() + 60, ""
        while not address and time.monotonic() < deadline:
            try:  # the scheduler creates the file, then writes it: an empty or partial file is not yet it
                address = json.loads(info.read_text())["address"]
            except (OSError, ValueError, KeyError):
                time.sleep(0.1)
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
                                       "--nworkers", "1", "--no-dashboard", "--preload", farm_cluster.PRELOAD], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(1, timeout=120)  # a loaded machine takes a while to start a worker
            assert list(client.run(_renderer_loaded).values()) == [True]  # before any task: the preload's work
        out = tmp_path / "out"
        code, record, err = _farm_json(shot, "-o", out / "s.####.exr", "--frames", "1:2", *RES, "--scheduler",
                                       address)
        assert code == 0, err
        assert record["rendered"] == [1.0, 2.0] and len(record["workers"]) == 1
        for f in (1, 2):
            np.testing.assert_array_equal(pixels(out / f"s.{f:04d}.exr"), serial[f])
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)


# Run on a worker: the renderer imported and Warp initialised (subedit.farm.preload). A lambda, so that
# Dask ships it by value (a worker need not import this test module).
_renderer_loaded = lambda: "subedit.render.shot" in sys.modules and sys.modules["subedit.farm.tasks"]._Worker.warp_ready  # noqa: E731


# Run on a worker or the scheduler: its watchdog tick and system monitor intervals (ms), and whether
# a worker samples its task thread (farm.cluster.LOCAL_CONFIG).
_periodic = lambda server: {k: server.periodic_callbacks[k].callback_time for k in ("tick", "monitor")}  # noqa: E731
_worker_settings = lambda dask_worker: (_periodic(dask_worker), __import__("dask").config.get(  # noqa: E731
    "distributed.worker.profile.enabled"))


def test_local_workers_preload_the_renderer():
    """Local workers have the renderer loaded before any task, and the local cluster's settings:
    no worker profiler, slow watchdog ticks (in the workers and in the scheduler)."""
    with farm_cluster.connect(workers=1) as client:
        assert list(client.run(_renderer_loaded).values()) == [True]
        assert list(client.run(_worker_settings).values()) == [({"tick": 1000, "monitor": 5000}, False)]
        assert client.run_on_scheduler(lambda dask_scheduler: _periodic(dask_scheduler)) == {"tick": 1000,
                                                                                            "monitor": 5000}


def test_unreachable_scheduler_is_one_line_and_exit_2(shot, tmp_path, monkeypatch):
    monkeypatch.setattr(farm_cluster, "CONNECT_TIMEOUT", 1.0)
    code, out, err = subedit("farm", "render", shot, "-o", tmp_path / "s.####.exr", "--frames", "1:2", *RES,
                             "--scheduler", "tcp://127.0.0.1:9")
    assert code == 2 and out == ""
    assert err.startswith("subedit farm: error: tcp://127.0.0.1:9: cannot reach the Dask scheduler")
    assert len(err.strip().splitlines()) == 1


def test_cuda_jobs_need_gpu_workers(dask_cluster, shot, tmp_path):
    code, _, err = subedit("farm", "render", shot, "-o", tmp_path / "s.####.exr", "--frames", "1:2", *RES,
                           "--device", "cuda", "--scheduler", dask_cluster[0])
    assert code == 2 and "no worker offers the resource GPU" in err and len(err.strip().splitlines()) == 1


def test_bad_farm_options_exit_2(shot, tmp_path):
    for args, message in ((["--device", "cuda:1"], "farm workers each own one device"),
                          (["--chunk", "0", "--workers", "1"], "--chunk must be at least 1"),
                          (["--frames", "1:3", "-o", tmp_path / "one.exr"], "has no frame token")):
        base = ["-o", tmp_path / "s.####.exr", "--frames", "1:2"] if "-o" not in args else []
        code, _, err = subedit("farm", "render", shot, *base, *args, *RES)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


# ------------------------------------------------------------------------------------ OpenJD
def test_openjd_template_validates_and_a_task_runs_with_openjd_run(shot, serial, tmp_path):
    job = shot.parent / "job.yaml"  # beside the stage: its paths are defaults relative to the template
    code, out, err = subedit("farm", "openjd", shot, "-o", job, "--frames", FRAMES, "--render-output",
                             shot.parent / "renders" / "s.####.exr", *RES, "--compression", "zip:1", "--json")
    assert code == 0, err
    record = json.loads(out)
    assert record["tasks"] == 6 and record["task_parameter"] == "Frame" and record["required_parameters"] == []
    import yaml

    template = yaml.safe_load(job.read_text())
    assert template["specificationVersion"] == "jobtemplate-2023-09"
    task = template["steps"][0]["parameterSpace"]["taskParameterDefinitions"][0]
    assert task == {"name": "Frame", "type": "INT", "range": "1-6"}
    assert template["steps"][0]["script"]["actions"]["onRun"]["args"][-4:] == ["--resolution", "32x32",
                                                                              "--compression", "zip:1"]
    run = subprocess.run([str(BIN / "openjd"), "run", str(job), "--step", "Render", "--task-param", "Frame=3",
                          "-p", f"Subedit={BIN / 'subedit'}"], capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    np.testing.assert_array_equal(pixels(shot.parent / "renders" / "s.0003.exr"), serial[3])
    assert not (shot.parent / "renders" / "s.0002.exr").exists()


def test_openjd_chunks_and_paths_outside_the_template_folder(shot, tmp_path):
    (tmp_path / "jobs").mkdir()
    template = openjd.job_template(shot, [1, 2, 3, 4, 5, 7, 9], tmp_path / "jobs", [str(tmp_path / "r.####.exr")],
                                   chunk=3)
    task = template["steps"][0]["parameterSpace"]["taskParameterDefinitions"][0]
    assert task == {"name": "Frames", "type": "STRING", "range": ["1:3", "4,5,7", "9"]}
    assert openjd.required_parameters(template) == ["Stage", "Output1"]  # above the template's folder
    assert str(shot) in template["parameterDefinitions"][0]["description"]
    with pytest.raises(InputError, match="does not validate"):
        openjd.validate({**template, "specificationVersion": "jobtemplate-1999-01"}, tmp_path)


def test_range_expressions_and_frame_specs():
    assert openjd.range_expression([1, 2, 3, 4]) == "1-4"
    assert openjd.range_expression([9, 1, 3, 5, 7, 10]) == "1-9:2,10"
    assert openjd.range_expression([1, 2, 5]) == "1,2,5"
    assert openjd.frame_spec([101.0, 102.0, 103.0]) == "101:103"
    assert openjd.frame_spec([1.0, 1.5, 2.0]) == "1:2x0.5"
    assert openjd.frame_spec([3.0]) == "3"
    assert jobs.chunked([1, 2, 3, 4, 5], 2) == [[1, 2], [3, 4], [5]]


# ------------------------------------------------------------------------ keys and output folders
def test_render_keys_follow_layers_static_and_time_sampled_files(shot):
    from subedit.usd import scene

    def frame_keys():
        stage, _ = scene.open_render_stage(str(shot))
        k = keys.stage_keys(stage, {"resolution": [32, 32]})
        return k.stage, [k.frame(float(f)) for f in range(1, 7)]

    stage0, frames0 = frame_keys()
    assert frame_keys() == (stage0, frames0) and len(set(frames0)) == 6  # deterministic, per frame
    textures.write_rgb(shot.parent / "dome_b.exr", np.ones((8, 16, 3), np.float32))
    stage1, frames1 = frame_keys()
    assert stage1 == stage0 and frames1[:4] == frames0[:4] and frames1[4] != frames0[4]
    albedo = texture_file(shot.parent / "wax.usda", "albedo")
    textures.write_rgb(albedo, textures.read_rgb(albedo) * 0.9)  # a static texture: every frame
    stage2, frames2 = frame_keys()
    assert stage2 != stage1 and not set(frames2) & set(frames1)
    edited = stage_io.open_stage(shot)
    edited.SetMetadataByDictKey("customLayerData", "note", "edited")
    stage_io.save_stage(edited, shot)
    assert frame_keys()[0] != stage2


def test_output_folders_are_locked_and_leftover_temporaries_removed(tmp_path):
    target = tmp_path / "out" / "s.0001.exr"
    target.parent.mkdir()
    leftover = atomic.temporary_sibling(target)  # what a worker killed mid-write leaves
    leftover.write_bytes(b"half a frame")
    other = target.parent / ".s.0001.notours.tmp.exr"
    other.write_bytes(b"keep")
    with jobs.locked_folders([target]):
        assert not leftover.exists() and other.exists()
        with pytest.raises(InputError, match="another farm job is writing to this folder"):
            with jobs.locked_folders([target.parent / "s.0002.exr"]):
                pass
    with jobs.locked_folders([target]):  # released
        pass


# ---------------------------------------------------------------------------------------- fit
def test_farm_fit_fits_each_capture_and_resumes(dask_cluster, tmp_path):
    for seed, name in ((1, "wax-a"), (2, "wax-b")):
        capture.generate_capture(analytic.demo_material(8, 6, seed=seed), tmp_path / name, beams="stride:2")
    out = tmp_path / "library"
    args = ["farm", "fit", tmp_path / "wax-a", tmp_path / "wax-b", "-o", out, "--segments", "8", "--scheduler",
            dask_cluster[0], "--json"]
    code, stdout, err = subedit(*args)
    assert code == 0, err
    record = json.loads(stdout)
    assert [Path(c).name for c in record["fitted"]] == ["wax-a", "wax-b"] and record["failed"] == []
    code, stdout, err = subedit("fit", tmp_path / "wax-a", "-o", tmp_path / "serial.usda", "--segments", "8", "--json")
    assert code == 0, err
    serial = json.loads(stdout)  # the fit is deterministic: the farm's equals the serial one
    assert record["captures"][0]["error"] == serial["error"]
    assert record["captures"][0]["iterations"] == serial["iterations"]
    from subedit.usd import material_io

    layer = stage_io.open_stage(out / "wax_a.usda")
    assert material_io.read_material(layer.GetPrimAtPath("/wax_a")).segments == 8
    code, stdout, _ = subedit(*args[:-1], "--resume", "--json")
    assert code == 0 and json.loads(stdout)["fitted"] == [] and len(json.loads(stdout)["skipped"]) == 2
