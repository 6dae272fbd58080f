"""Output sets (docs/design.md section 6.5): a failure at any write or rename, a kill, or a full disk
leaves the old output whole; outputs never replace inputs or foreign files; bakes never collide."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdShade
from subedit.edit import bake
from subedit.errors import InputError
from subedit.io import atomic, frame_writer, images, limits, textures
from subedit.model import analytic
from subedit.testing import kills
from subedit.usd import material_io, stage_io

from .conftest import run_subedit, texture_file


@pytest.fixture(scope="module")
def two_materials():
    """Two different 8 x 6 materials: the old and the new content of one output."""
    return analytic.demo_material(width=8, height=6, seed=3), analytic.demo_material(width=8, height=6, seed=4)


def read_back(layer: Path) -> np.ndarray:
    """The albedo, range and shape a layer's material reads as, flattened (to compare whole sets)."""
    stage = Usd.Stage.Open(str(layer))
    m = material_io.read_material(stage.GetPrimAtPath("/Wax"))
    return np.concatenate([m.albedo.ravel(), m.range.ravel(), m.shape.ravel()])


def leftovers(folder: Path) -> list[str]:
    """Hidden staging or temporary files left in ``folder`` or below (lock files and the bake cache excepted)."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*")
                  if not p.name.endswith(".lock") and p.name not in (".subedit-cache", bake.VERSIONS_DIR))


class Injected(OSError):
    """An injected failure (ENOSPC: the disk filled up there)."""

    def __init__(self, where: str) -> None:
        super().__init__(errno.ENOSPC, os.strerror(errno.ENOSPC), where)


def count_calls(monkeypatch, name: str, action) -> list[int]:
    """Wrap ``atomic.<name>``; the wrapper calls ``action(n, *args)`` first (n counts from 1)."""
    real = getattr(atomic, name)
    calls = [0]

    def wrapper(*args, **kwargs):
        calls[0] += 1
        action(calls[0], *args)
        return real(*args, **kwargs)

    monkeypatch.setattr(atomic, name, wrapper)
    return calls


@pytest.mark.parametrize("point", ["rename", "check_written"])
def test_a_failure_at_every_write_and_rename_keeps_the_old_fit(tmp_path, two_materials, monkeypatch, point):
    """Fail the k-th rename (or the k-th write's check) of a second write_material over a first, for
    every k: each failure is one InputError, the layer still reads as the old set, nothing is left."""
    old, new = two_materials
    layer = material_io.write_material(old, tmp_path / "wax.usda", name="Wax")
    before = read_back(layer)
    files_before = sorted(p.name for p in (tmp_path / "textures").iterdir())
    total = count_calls(monkeypatch, point, lambda n, *a: None)
    material_io.write_material(new, tmp_path / "probe" / "wax.usda", name="Wax")
    steps = total[0]
    assert steps >= 4  # three textures and the layer at least
    for k in range(1, steps + 1):
        def fail_at(n, *args, k=k):
            if n == k:
                raise Injected(str(args[0]))
        monkeypatch.undo()
        count_calls(monkeypatch, point, fail_at)
        with pytest.raises(InputError, match="No space left on device"):
            material_io.write_material(new, layer, name="Wax")
        monkeypatch.undo()
        assert np.array_equal(read_back(layer), before), f"{point} #{k}"
        assert sorted(p.name for p in (tmp_path / "textures").iterdir()) == files_before, f"{point} #{k}"
        assert leftovers(tmp_path) == [], f"{point} #{k}"
    material_io.write_material(new, layer, name="Wax")  # and then it works, and the old textures go
    assert not np.array_equal(read_back(layer), before)
    assert len(list((tmp_path / "textures").iterdir())) == 3


KILLER = """
from subedit.model import analytic
from subedit.usd import material_io
material_io.write_material(analytic.demo_material(width=8, height=6, seed=4), sys.argv[1], name="Wax")
"""


def killed_at(k: int, layer: Path) -> int:
    """Write the new material over ``layer`` in a process killed at its k-th publishing rename; its exit code."""
    return kills.killed_at_rename(k, KILLER, str(layer))


def test_a_kill_at_every_rename_leaves_the_old_or_the_new_fit(tmp_path, two_materials):
    """A process killed at each publishing rename of write_material (those inside the staging folder
    publish nothing; the in-process test above fails each of them): the layer reads as the whole
    old set or the whole new one, and the next run removes what the killed one left."""
    old, new = two_materials
    layer = material_io.write_material(old, tmp_path / "wax.usda", name="Wax")
    sets = {"old": read_back(layer), "new": read_back(material_io.write_material(new, tmp_path / "n" / "wax.usda",
                                                                                name="Wax"))}
    seen = []
    for k in range(1, 30):
        code = killed_at(k, layer)
        if code == 0:
            break  # fewer renames than k: this run finished
        assert code == kills.KILLED
        now = read_back(layer)
        seen.append([name for name, values in sets.items() if np.array_equal(now, values)])
        material_io.write_material(old, layer, name="Wax")  # back to the old set, cleaning up
        assert leftovers(tmp_path) == [] and len(list((tmp_path / "textures").iterdir())) == 3
    # Every kill comes before a rename, the layer's last of all: each left the whole old set.
    assert len(seen) == 4 and seen == [["old"]] * len(seen)


def test_a_frame_s_outputs_are_published_as_one_set(tmp_path, monkeypatch):
    """write_frames (``-o a.exr -o b.png``, in two folders): a failure at any file's write check
    publishes none of the new files; the same file twice is refused."""
    paths = [tmp_path / "a.exr", tmp_path / "review" / "a.png"]
    old, new = np.full((4, 4, 3), 0.25, np.float32), np.full((4, 4, 3), 0.75, np.float32)
    images.write_frames(paths, old)
    before = [p.read_bytes() for p in paths]
    calls = count_calls(monkeypatch, "check_written", lambda n, *a: None)
    images.write_frames([tmp_path / "probe" / p.name for p in paths], new)
    steps = calls[0]
    assert steps >= 4  # each file checked as written and again before the renames
    for k in range(1, steps + 1):
        def fail_at(n, *args, k=k):
            if n == k:
                raise Injected(str(args[0]))
        monkeypatch.undo()
        count_calls(monkeypatch, "check_written", fail_at)
        with pytest.raises(InputError, match="a.(exr|png): cannot write .*No space left"):
            images.write_frames(paths, new)
        monkeypatch.undo()
        assert [p.read_bytes() for p in paths] == before, k
        assert leftovers(tmp_path) == [], k
    with pytest.raises(InputError, match="a.exr: written twice"):
        images.write_frames([paths[0], tmp_path / "." / "a.exr"], new)


FRAME_KILLER = """
import numpy as np
from subedit.io import images
images.write_frames([os.path.join(sys.argv[1], "a.exr"), os.path.join(sys.argv[1], "a.png")],
                    np.full((4, 4, 3), 0.75, np.float32), {"subedit:renderKey": "new"})
"""


def test_a_frame_killed_between_its_renames_keeps_every_file_whole(tmp_path):
    """The documented limit of a set of independent files: killed before its first rename a frame keeps
    the old set; killed between two renames each file is whole, old or new, its render key says which
    (``farm render --resume`` renders such a frame again), and the temporaries go with the next job."""
    from subedit.farm import jobs, keys

    paths = [tmp_path / "a.exr", tmp_path / "a.png"]
    images.write_frames(paths, np.full((4, 4, 3), 0.25, np.float32), {"subedit:renderKey": "old"})
    for k, expected, code in ((1, ["old", "old"], kills.KILLED), (2, ["new", "old"], kills.KILLED),
                              (3, ["new", "new"], 0)):
        assert kills.killed_at_rename(k, FRAME_KILLER, str(tmp_path)) == code
        assert [keys.output_key(p) for p in paths] == expected, k
        assert textures.read_exr(paths[0])[0].shape == (4, 4, 3) and images.image_size(paths[1]) == (4, 4)
        assert len(leftovers(tmp_path)) == (3 - k if code else 0), k
        jobs.remove_temporaries(paths)
        assert leftovers(tmp_path) == []
        images.write_frames(paths, np.full((4, 4, 3), 0.25, np.float32), {"subedit:renderKey": "old"})


def _gated_writes(monkeypatch, fail: set[int] = frozenset()) -> list[threading.Event]:
    """images.write_frames held until frame k's event is set (frames named f<k>.exr; ``fail``: those
    that then fail as on a full disk); the writer's threads call it through the module."""
    gates = [threading.Event() for _ in range(4)]
    real = images.write_frames

    def gated(paths, rgb, metadata=None, **kw):
        k = int(Path(paths[0]).stem[1:])
        assert gates[k].wait(30)
        if k in fail:
            raise InputError(f"{paths[0]}: cannot write rendered frame (No space left on device)")
        return real(paths, rgb, metadata, **kw)

    monkeypatch.setattr(images, "write_frames", gated)
    return gates


def _frame(k: int) -> np.ndarray:
    return np.full((4, 4, 3), 0.25 * (k + 1), np.float32)


def test_frames_are_written_behind_the_render_and_reported_in_order(tmp_path, monkeypatch):
    """FrameWriter: a frame is handed over at once while a writer is free, the next waits while every
    writer is busy (or the memory holds no more frames), and the writes are reported in the frames'
    order, whichever finished first, each file whole."""
    gates = _gated_writes(monkeypatch)
    paths = [[tmp_path / f"f{k}.exr"] for k in range(3)]
    with frame_writer.FrameWriter(threads=2) as writer:
        writer.submit(0, paths[0], _frame(0))
        writer.submit(1, paths[1], _frame(1))
        third = threading.Thread(target=writer.submit, args=(2, paths[2], _frame(2)))
        third.start()
        third.join(0.3)
        assert third.is_alive()  # two writes in flight: the third frame waits for a writer
        gates[1].set()
        third.join(30)
        assert not third.is_alive()
        assert writer.done() == []  # frame 1 is written, but frame 0 is reported first
        gates[0].set()
        gates[2].set()
        written = writer.close()
    assert [w.key for w in written] == [0, 1, 2] and [w.paths for w in written] == paths
    assert all(w.error is None and w.seconds > 0 for w in written)
    for k in range(3):
        np.testing.assert_array_equal(textures.read_exr(paths[k][0])[0], _frame(k))
    assert leftovers(tmp_path) == []

    # Memory for one frame in flight: the second waits for the first whatever the threads.
    per_frame = 4 * 4 * frame_writer.BYTES_PER_PIXEL_IN_FLIGHT
    monkeypatch.setattr(limits, "available_memory", lambda: int(1.5 * per_frame / limits.MEMORY_FRACTION))
    gates = _gated_writes(monkeypatch)
    with frame_writer.FrameWriter(threads=4) as writer:
        writer.submit(0, [tmp_path / "f0.exr"], _frame(0))
        second = threading.Thread(target=writer.submit, args=(1, [tmp_path / "f1.exr"], _frame(1)))
        second.start()
        second.join(0.3)
        assert second.is_alive()
        gates[0].set()
        gates[1].set()
        second.join(30)
        assert [w.key for w in writer.close()] == [0, 1]


@pytest.mark.parametrize("keep_going", [False, True])
def test_no_frame_is_written_after_a_failed_one_unless_the_writer_keeps_going(tmp_path, monkeypatch, keep_going):
    """A failed write publishes nothing of its frame; ``subedit render``'s writer then refuses the next
    frame with that error (one writer: frame 2 is handed over after the failure, never written), a farm
    chunk's keeps going and reports it."""
    gates = _gated_writes(monkeypatch, fail={1})
    for gate in gates:
        gate.set()
    paths = [[tmp_path / f"f{k}.exr"] for k in range(3)]
    with frame_writer.FrameWriter(threads=1, keep_going=keep_going) as writer:
        writer.submit(0, paths[0], _frame(0))
        writer.submit(1, paths[1], _frame(1))
        if not keep_going:
            with pytest.raises(InputError, match=r"f1.exr: cannot write rendered frame \(No space left"):
                writer.submit(2, paths[2], _frame(2))
        else:
            writer.submit(2, paths[2], _frame(2))
        written = writer.close()
    assert [w.key for w in written] == [0, 1, 2][:3 if keep_going else 2]
    assert written[1].paths == [] and "No space left" in str(written[1].error)
    assert sorted(p.name for p in tmp_path.iterdir()) == (["f0.exr", "f2.exr"] if keep_going else ["f0.exr"])


def test_stale_staging_is_removed_but_a_live_one_kept(tmp_path):
    dead = tmp_path / f"{atomic.STAGING_PREFIX}dead"  # its run died holding the lock: the lock is free
    dead.mkdir()
    (dead / ".owner.lock").touch()
    (dead / "000.exr").write_bytes(b"x")
    unlocked, young = (tmp_path / f"{atomic.STAGING_PREFIX}{name}" for name in ("unlocked", "young"))
    unlocked.mkdir()
    young.mkdir()  # no lock yet: a run between its mkdir and its lock, kept for a grace period
    os.utime(unlocked, (0, 0))
    with atomic.OutputSet(tmp_path, "test set") as live:
        with atomic.OutputSet(tmp_path, "second set") as other:
            assert live.staging.exists() and not dead.exists()  # the live run's lock is held
            assert not unlocked.exists() and young.exists()
            young.rmdir()
            atomic.write_bytes(other.stage("b.txt").staged, b"b")
        atomic.write_bytes(live.stage("a.txt").staged, b"a")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


def test_output_set_names_by_content_and_publishes_nothing_on_error(tmp_path):
    with atomic.OutputSet(tmp_path, "set") as out:
        data = out.stage("t/data.bin", content_addressed=True)
        atomic.write_bytes(data.staged, b"payload")
        final = out.published_path(data)
        index = out.stage("index.txt")
        atomic.write_bytes(index.staged, final.name.encode())
    assert final.name == f"data.{atomic.file_digest(final)[:12]}.bin" and final.read_bytes() == b"payload"
    with pytest.raises(RuntimeError), atomic.OutputSet(tmp_path, "set") as out:
        atomic.write_bytes(out.stage("index.txt").staged, b"other")
        raise RuntimeError("fails before publishing")
    assert (tmp_path / "index.txt").read_text() == final.name and leftovers(tmp_path) == []
    with pytest.raises(InputError, match="only 0 bytes written"), atomic.OutputSet(tmp_path, "set") as out:
        out.stage("index.txt").staged.write_bytes(b"")  # a writer that lost its data without saying so
    assert (tmp_path / "index.txt").read_text() == final.name


def test_write_image_checks_close(tmp_path, monkeypatch):
    """OpenImageIO's close is where a full disk shows: a False close is an error, the old file stays."""
    import OpenImageIO as oiio

    target = textures.write_rgb(tmp_path / "t.exr", np.ones((2, 2, 3), np.float32))
    real = oiio.ImageOutput.create

    class FailingClose:
        def __init__(self, out):
            self.out = out

        def __getattr__(self, name):
            return getattr(self.out, name)

        def close(self):
            self.out.close()
            return False

    monkeypatch.setattr(oiio.ImageOutput, "create", lambda path: FailingClose(real(path)))
    with pytest.raises(InputError, match=r"t.exr: cannot write EXR"):
        textures.write_rgb(target, np.zeros((2, 2, 3), np.float32))
    monkeypatch.undo()
    assert np.all(textures.read_rgb(target) == 1.0) and leftovers(tmp_path) == []


@pytest.fixture
def full_disk(tmp_path):
    """A real 2 MiB tmpfs (root only): the folder and a function that fills it."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", mount], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")

    def fill() -> None:
        try:
            with open(mount / "filler", "wb") as f:
                while True:
                    f.write(b"\0" * 4096)
                    f.flush()
        except OSError:
            pass
    yield mount, fill
    subprocess.run(["umount", "-l", mount], check=False)


def test_full_disk_keeps_the_old_outputs(full_disk, two_materials):
    """On a real full file system: a fit's layer, a frame and a bake fail with one InputError each,
    and the old ones read back unchanged."""
    folder, fill = full_disk
    old, new = two_materials
    layer = material_io.write_material(old, folder / "wax.usda", name="Wax")
    frame = images.write_frame(folder / "r.exr", np.full((4, 4, 3), 0.5, np.float32))
    shot = folder / "shot.usda"
    stage = Usd.Stage.CreateNew(str(shot))
    stage.GetRootLayer().subLayerPaths.append("./wax.usda")
    stage.GetRootLayer().Save()
    edit = Sdf.Layer.CreateNew(str(folder / "edit.usda"))
    stage.GetRootLayer().subLayerPaths.insert(0, "./edit.usda")
    stage.GetRootLayer().Save()
    with Usd.EditContext(stage, Usd.EditTarget(edit)):
        op = stage.DefinePrim("/Wax/Darker", "SubEditAdjustOp")
        op.GetAttribute("subedit:target").Set("albedo")
        op.GetAttribute("subedit:scale").Set((0.5, 0.5, 0.5))
        stage.GetPrimAtPath("/Wax").GetRelationship("subedit:edits").AddTarget(op.GetPath())
    edit.Save()
    baked = bake.bake_stage(stage_io.open_stage(shot), folder / "baked")[0].files
    before = {"layer": read_back(layer), "frame": textures.read_rgb(frame),
              "bake": textures.read_rgb(baked[material_io.ALBEDO])}
    fill()
    with pytest.raises(InputError, match="cannot write .*(disk full|No space left)"):
        material_io.write_material(new, layer, name="Wax")
    with pytest.raises(InputError, match="r.exr"):
        images.write_frame(frame, np.zeros((4, 4, 3), np.float32))
    edit_text = (folder / "edit.usda").read_text()
    with Usd.EditContext(stage, Usd.EditTarget(edit)):
        stage.GetPrimAtPath("/Wax/Darker").GetAttribute("subedit:scale").Set((0.25, 0.25, 0.25))
    with pytest.raises(InputError, match="baked|cache|No space left"):
        bake.bake_stage(stage, folder / "baked")  # a new cache key: computed, and its entry cannot be written
    with pytest.raises(InputError, match="edit.usda: cannot write layer"):
        stage_io.save_layer(edit)
    (folder / "filler").unlink()
    assert np.array_equal(read_back(layer), before["layer"])
    assert np.array_equal(textures.read_rgb(frame), before["frame"])
    assert np.array_equal(textures.read_rgb(baked[material_io.ALBEDO]), before["bake"])
    assert (folder / "edit.usda").read_text() == edit_text
    assert leftovers(folder) == []


# --------------------------------------------------------------------------- foreign files, collisions


def test_fit_output_must_be_a_layer_and_never_a_foreign_file(tmp_path, small_material):
    manifest = tmp_path / "cap" / "manifest.json"
    manifest.parent.mkdir()
    manifest.write_text("{}")
    with pytest.raises(InputError, match=r"manifest.json: a material layer must be a \.usd"):
        material_io.write_material(small_material, manifest, name="Wax")
    shot = tmp_path / "shot.usda"
    foreign = Usd.Stage.CreateNew(str(shot))
    foreign.GetRootLayer().Save()
    del foreign  # else the layer registry would keep serving its old content in this process
    text = shot.read_text()
    with pytest.raises(InputError, match="shot.usda: exists and is not a SubEdit material layer with /Wax"):
        material_io.write_material(small_material, shot, name="Wax")
    assert shot.read_text() == text and not (tmp_path / "textures").exists()
    material_io.write_material(small_material, shot, name="Wax", force=True)
    assert UsdShade.Material(Usd.Stage.Open(str(shot)).GetPrimAtPath("/Wax"))
    result = run_subedit("fit", manifest.parent, "-o", shot.with_name("cap.txt"))
    assert result.returncode == 2 and "cap.txt: a material layer must be" in result.stderr
    assert "Traceback" not in result.stderr


def test_two_layers_in_one_folder_never_share_textures(tmp_path, two_materials):
    a = material_io.write_material(two_materials[0], tmp_path / "a.usda", name="Wax")
    b = material_io.write_material(two_materials[1], tmp_path / "b.usda", name="Wax")
    assert texture_file(a, "albedo") != texture_file(b, "albedo")
    assert not np.array_equal(read_back(a), read_back(b))
    assert np.array_equal(read_back(a), read_back(material_io.write_material(two_materials[0], tmp_path / "c" /
                                                                             "a.usda", name="Wax")))


def _shot_of_two(tmp_path, material) -> Path:
    """A shot with /A/Wax and /B/Wax, each referencing one material layer, and an edit on /B/Wax."""
    material_io.write_material(material, tmp_path / "mat" / "wax.usda", name="Wax")
    stage = Usd.Stage.CreateNew(str(tmp_path / "shot.usda"))
    for parent in ("/A", "/B"):
        stage.DefinePrim(parent, "Scope")
        stage.DefinePrim(f"{parent}/Wax").GetReferences().AddReference("./mat/wax.usda", "/Wax")
    op = stage.DefinePrim("/B/Wax/Half", "SubEditAdjustOp")
    op.GetAttribute("subedit:target").Set("albedo")
    op.GetAttribute("subedit:scale").Set((0.5, 0.5, 0.5))
    stage.GetPrimAtPath("/B/Wax").GetRelationship("subedit:edits").AddTarget(op.GetPath())
    stage.GetRootLayer().Save()
    return tmp_path / "shot.usda"


def test_bake_names_by_prim_path_and_refuses_the_input_folder(tmp_path, small_material):
    shot = _shot_of_two(tmp_path, small_material)
    results = bake.bake_stage(stage_io.open_stage(shot), tmp_path / "out")
    names = sorted(p.name for r in results for p in r.files.values())
    assert names == sorted(f"{p}.Wax_{k}.exr" for p in "AB" for k in ("albedo", "range", "shape"))
    a, b = (textures.read_rgb(tmp_path / "out" / f"{p}.Wax_albedo.exr") for p in "AB")
    assert np.allclose(b, 0.5 * a, rtol=1e-6)
    result = run_subedit("bake", shot, "-o", tmp_path / "mat" / "textures")
    assert result.returncode == 2 and "holds the stage's input" in result.stderr
    assert "Traceback" not in result.stderr
    assert sorted(p.name for p in (tmp_path / "mat" / "textures").iterdir()) == sorted(
        texture_file(tmp_path / "mat" / "wax.usda", k).name for k in ("albedo", "range", "shape"))


def baked_files(out: Path) -> np.ndarray:
    """Every baked texture of /A/Wax and /B/Wax, read through the names users see, concatenated."""
    return np.concatenate([textures.read_exr(out / f"{p}.Wax_{k}.exr")[0].ravel()
                           for p in "AB" for k in ("albedo", "range", "shape")])


STRACED = "rename,renameat,renameat2"


def strace_killed_at(k: int, *command) -> int:
    """Run ``command`` under strace, killed (SIGKILL) at its k-th rename system call, before the rename."""
    return subprocess.run(["strace", "-f", "-qq", "-o", os.devnull, "-e", f"trace={STRACED}", "-e",
                           f"inject={STRACED}:signal=KILL:when={k}", *map(str, command)],
                          capture_output=True).returncode


def publishing_renames(log: Path, *command) -> list[int]:
    """The 1-based indices of ``command``'s renames whose destination is outside every hidden temporary
    (``.NAME.ID.tmp``): those that change what a reader of the output sees."""
    subprocess.run(["strace", "-f", "-qq", "-o", str(log), "-e", f"trace={STRACED}", *map(str, command)],
                   check=True, capture_output=True)
    calls = [line for line in log.read_text().splitlines() if "rename" in line and "resumed" not in line]
    return [i + 1 for i, line in enumerate(calls) if ".tmp" not in line.rsplit('", "', 1)[-1].split('"')[0]]


def strace_works() -> bool:
    """Whether strace is installed and may trace here (a container may forbid ptrace)."""
    return shutil.which("strace") is not None and subprocess.run(
        ["strace", "-qq", "-o", os.devnull, "true"], capture_output=True).returncode == 0


def test_a_bake_killed_at_every_rename_leaves_the_old_or_the_new_bake(tmp_path, two_materials):
    """``subedit bake`` over an older bake of other base textures (so all six files differ), killed by
    strace (else by exiting, where strace cannot run) at each rename that publishes something (and
    at one inside a cache entry being built):
    the names users see read as the whole old bake of both materials or the whole new one, and the
    next bake cleans up after the killed one."""
    old, new = two_materials
    shot = _shot_of_two(tmp_path, old)
    pristine, probe, out = tmp_path / "pristine", tmp_path / "probe", tmp_path / "out"
    assert run_subedit("bake", shot, "-o", pristine).returncode == 0
    material_io.write_material(new, tmp_path / "mat" / "wax.usda", name="Wax")
    command = [sys.executable, "-m", "subedit_tools.main", "bake", shot, "-o"]
    shutil.copytree(pristine, probe, symlinks=True)
    if strace_works():  # a real SIGKILL at the system call
        points = publishing_renames(tmp_path / "renames.log", *command, probe)
        assert points[0] > 1  # renames inside the cache entries' hidden folders come first

        def killed(k: int) -> bool:
            return strace_killed_at(k, *command, out) == -signal.SIGKILL
    else:  # no strace here: the process exits at the k-th publishing rename of io.atomic
        assert run_subedit("bake", shot, "-o", probe).returncode == 0
        points = [1, 2, 3, 4]

        def killed(k: int) -> bool:
            return kills.killed_at_rename(k, kills.SUBEDIT, "bake", str(shot), "-o", str(out)) == kills.KILLED
    sets = {"old": baked_files(pristine), "new": baked_files(probe)}
    assert not np.array_equal(sets["old"], sets["new"])
    assert len(points) == 4  # two cache entries, the version folder, the switch
    seen = []
    for k in [1, *points] if points[0] > 1 else points:
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(pristine, out, symlinks=True)  # the old bake, its links as links
        assert killed(k), k
        now = baked_files(out)
        seen.append([name for name, values in sets.items() if np.array_equal(now, values)])
        assert run_subedit("bake", shot, "-o", out).returncode == 0
        assert np.array_equal(baked_files(out), sets["new"]) and leftovers(out) == [], k
        assert len(list((out / bake.VERSIONS_DIR).glob("v.*"))) == 1, k
    assert seen == [["old"]] * len(seen), seen  # every kill comes before a rename, the switch's last of all


def test_bake_links_through_one_version_and_adopts_plain_files(tmp_path, small_material):
    """Output names are links into the published version; a material baked alone keeps the others'
    files; plain files an older bake left are taken over, and a foreign link is replaced."""
    shot = _shot_of_two(tmp_path, small_material)
    out = tmp_path / "out"
    out.mkdir()
    (out / "A.Wax_albedo.exr").write_bytes(b"an older toolkit's bake")
    (out / "B.Wax_range.exr").symlink_to(tmp_path / "mat" / "wax.usda")
    stage = stage_io.open_stage(shot)
    first = bake.bake_stage(stage, out, ["/B/Wax"])
    assert (out / "A.Wax_albedo.exr").read_bytes() == b"an older toolkit's bake"  # not baked: left as it was
    assert os.readlink(out / "B.Wax_range.exr") == f"{bake.VERSIONS_DIR}/{bake.CURRENT}/B.Wax_range.exr"
    second = bake.bake_stage(stage, out, ["/A/Wax"])
    assert all(p.is_symlink() and p.parent == out for r in first + second for p in r.files.values())
    a, b = (textures.read_rgb(out / f"{p}.Wax_albedo.exr") for p in "AB")
    assert np.allclose(b, 0.5 * a, rtol=1e-6)  # B's bake survived A's, alone
    assert len(list((out / bake.VERSIONS_DIR).glob("v.*"))) == 1
    assert sorted(p.name for p in (out / bake.VERSIONS_DIR / bake.CURRENT).iterdir()) == sorted(
        f"{p}.Wax_{k}.exr" for p in "AB" for k in ("albedo", "range", "shape"))


def test_concurrent_bakes_of_two_materials_into_one_folder_both_survive(tmp_path, small_material):
    shot = _shot_of_two(tmp_path, small_material)
    out = tmp_path / "out"
    procs = [subprocess.Popen([sys.executable, "-m", "subedit_tools.main", "bake", str(shot), "-o", str(out),
                               "--material", prim], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for prim in ("/A/Wax", "/B/Wax")]
    for proc in procs:
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
    a, b = (textures.read_rgb(out / f"{p}.Wax_albedo.exr") for p in "AB")
    assert np.allclose(b, 0.5 * a, rtol=1e-6)
    assert sorted(p.name for p in (out / bake.VERSIONS_DIR / bake.CURRENT).iterdir()) == sorted(
        f"{p}.Wax_{k}.exr" for p in "AB" for k in ("albedo", "range", "shape"))
    assert leftovers(out) == []


def test_a_corrupt_cache_entry_is_rebuilt(tmp_path, small_material):
    shot = _shot_of_two(tmp_path, small_material)
    first = bake.bake_stage(stage_io.open_stage(shot), tmp_path / "out")
    entry = next(p for p in (tmp_path / "out" / ".subedit-cache").iterdir() if (p / "B.Wax_albedo.exr").exists())
    (entry / "B.Wax_albedo.exr").write_bytes(b"\0" * 10)
    again = bake.bake_stage(stage_io.open_stage(shot), tmp_path / "out")
    assert [r.cached for r in again] == [True, False]
    assert np.array_equal(again[1].material.albedo, first[1].material.albedo)


@pytest.mark.parametrize("asset", ["/dev/zero", "fifo"])
def test_bake_refuses_assets_that_are_not_regular_files(tmp_path, small_material, asset):
    shot = _shot_of_two(tmp_path, small_material)
    if asset == "fifo":
        asset = str(tmp_path / "fifo")
        os.mkfifo(asset)
    stage = stage_io.open_stage(shot)
    stage.GetPrimAtPath("/B/Wax/Half").GetAttribute("subedit:mask").Set(Sdf.AssetPath(asset))
    with pytest.raises(InputError, match="not a regular file"):
        bake.cache_key(stage.GetPrimAtPath("/B/Wax"), [stage.GetPrimAtPath("/B/Wax/Half")], False)


def test_capture_folder_left_by_a_killed_run_is_cleaned(tmp_path):
    target = tmp_path / "cap"
    stale = atomic.temporary_folder(target)
    atomic._release(stale)  # as if its process had died
    live = atomic.temporary_folder(target)
    assert not stale.exists() and live.exists()
    atomic.discard_folder(live)
    assert list(tmp_path.iterdir()) == []
