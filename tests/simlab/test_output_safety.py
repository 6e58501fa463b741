"""`simlab render` never loses data: real C3VD files survive --overwrite, a busy folder is refused,
every seed renders, Ctrl-C stops at a frame boundary, resume re-checks what it keeps, files get the umask.

Oracles: byte-for-byte copies of the files before the command; a lock held by the test itself; the
sampler-seed formula written out; the frames' recorded SHA-256; the mode a plain ``open()`` gives.
"""

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from colonorm.files import MANIFEST, OwnedFolder
from simlab import c3vd
from simlab.cli import main
from simlab.config import apply_overrides, load_scene
from simlab.render import sampler_seed
from simlab.sequence import OutputError, frame_seed, render_sequence

ROOT = Path(__file__).resolve().parents[2]
PRESET = ROOT / "scenes" / "barrel.toml"
TINY = ["--resolution", "32", "24", "--spp", "1", "--no-progress"]


def small(frames=2, spp=1, **kw):
    return apply_overrides(load_scene(PRESET), frames=frames, resolution=(32, 24), spp=spp, **kw)


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def fake_real_c3vd(folder: Path) -> dict:
    """A folder as C3VD ships it: frames, pose.txt, coverage_mesh.obj, no meta.json, no manifest."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(3):
        files = c3vd.frame_files(i, rng.random((24, 32, 3)), rng.random((24, 32)) * 90, np.tile([0, 0, -1.0], (24, 32, 1)),
                                 np.zeros((24, 32), bool), np.zeros((24, 32), bool))
        for name, data in files.items():
            if "specular" not in name:
                (folder / name).write_bytes(data)
    (folder / "pose.txt").write_text(c3vd.format_poses(np.tile(np.eye(4), (3, 1, 1))))
    (folder / "coverage_mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return snapshot(folder)


def test_overwrite_never_touches_real_c3vd_files(tmp_path, capsys):
    """Reproduction: these file names are all names simlab writes; before manifests, --overwrite deleted them all."""
    real = tmp_path / "cecum_t1_a"
    before = fake_real_c3vd(real)
    for extra in ([], ["--overwrite"]):
        with pytest.raises(SystemExit) as e:
            main(["render", str(PRESET), "--out", str(real), "--frames", "2", *TINY, *extra])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "did not write (no manifest.jsonl: " in err and "0000_color.png" in err
        assert snapshot(real) == before  # not one byte changed, nothing added


def test_overwrite_removes_only_what_simlab_recorded(tmp_path):
    out = tmp_path / "s"
    render_sequence(small(), out, progress=False)
    listed = {json.loads(x).get("path") for x in (out / MANIFEST).read_text().splitlines()[1:]}
    assert {c3vd.frame_name(1, "color"), "meta.json", "pose.txt", "colon.ply"} <= listed
    (out / "my_notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="holds files simlab render did not write: my_notes.txt"):
        render_sequence(small(spp=2), out, overwrite=True, progress=False)
    (out / "my_notes.txt").unlink()
    render_sequence(small(spp=2), out, overwrite=True, progress=False)
    assert json.loads((out / "meta.json").read_text())["config"]["render"]["spp"] == 2


def test_a_locked_folder_is_refused_before_anything_is_written(tmp_path, capsys):
    """Reproduction: two renders into one folder both ran and could mix their frames."""
    out = tmp_path / "busy"
    holder = OwnedFolder(out, "simlab render").open()  # another run holds the folder
    try:
        with pytest.raises(SystemExit) as e:
            main(["render", str(PRESET), "--out", str(out), "--frames", "2", *TINY])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and f"is in use by another run (pid {os.getpid()}" in err
        assert sorted(p.name for p in out.iterdir()) == [".colonorm.lock"]
    finally:
        holder.close()
    main(["render", str(PRESET), "--out", str(out), "--frames", "2", *TINY])  # free again: renders
    assert c3vd.frame_complete(out, 1)


@pytest.mark.parametrize("seed", [0, 1, 42948, 42949, 2**32 // 100003 + 1, 2**32 - 1, 2**40 + 3])
def test_sampler_seed_covers_every_seed(seed):
    """Reproduction: seed scheme 1's ``seed * 100003 + i`` overflowed Mitsuba's uint32 from seed 42949 on; the
    registry's 64-bit frame seeds (scheme 2) are folded into the same range."""
    for i in (0, 1, 10_000):
        s = sampler_seed(frame_seed(seed, i, seed_scheme=1))
        assert 0 <= s < 2**32 and s == (seed * 100003 + i) % 2**32
        if seed * 100003 + i < 2**32:
            assert s == seed * 100003 + i  # renders of seeds that always worked are unchanged
        assert 0 <= sampler_seed(frame_seed(seed, i)) < 2**32
    with pytest.raises(ValueError, match="seed: expected an integer >= 0"):
        sampler_seed(-1)


def test_a_seed_past_the_old_limit_renders(tmp_path):
    out = tmp_path / "big_seed"
    render_sequence(small(frames=1, seed=42949), out, progress=False)
    assert json.loads((out / "meta.json").read_text())["complete"] and c3vd.frame_complete(out, 0)


def test_frames_and_meta_get_the_umask_mode(tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "shared"
        render_sequence(small(frames=1), out, progress=False)
    finally:
        os.umask(old)
    for name in ("0000_color.png", "0000_depth.tiff", "meta.json", "pose.txt", "colon.ply", MANIFEST):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o644, name


def test_ctrl_c_stops_at_a_frame_boundary_and_a_rerun_finishes(tmp_path):
    out = tmp_path / "interrupted"
    cmd = [sys.executable, "-m", "simlab.cli", "render", str(PRESET), "--out", str(out), "--frames", "40",
           "--resolution", "48", "32", "--spp", "4", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "0001_color.png").exists():
        assert proc.poll() is None and time.time() < deadline, proc.stderr.read() if proc.poll() is not None else "timeout"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1].strip()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.splitlines()[-1].startswith("simlab: interrupted:")
    assert "run the same command again" in err
    meta = json.loads((out / "meta.json").read_text())
    assert not meta["complete"]
    done = [i for i in range(40) if (out / c3vd.frame_name(i, "color")).exists()]
    assert 2 <= len(done) < 40 and done == list(range(len(done)))
    with OwnedFolder(out, "simlab render") as f:  # every frame on disk is whole: its files match their hashes
        assert all(f.verified(c3vd.frame_name(i, k)) for i in done for k in c3vd.FRAME_FILES)
        assert not [p for p in f.foreign()]
    cfg = apply_overrides(load_scene(PRESET), frames=40, resolution=(48, 32), spp=4)
    stats = render_sequence(cfg, out, progress=False)
    assert stats.frames_resumed == len(done) and stats.frames_rendered == 40 - len(done)
    assert json.loads((out / "meta.json").read_text())["complete"]


def test_calibrate_and_demo_refuse_folders_with_a_users_files(tmp_path, capsys):
    from simlab.demo import cli as demo

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "calibration.json").write_text("my calibration")
    seq = tmp_path / "seq"
    render_sequence(small(frames=1), seq, progress=False)
    with pytest.raises(SystemExit) as e:
        main(["calibrate", str(seq), "--out", str(mine), "--iterations", "1", "--overwrite", "--no-progress"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "holds files simlab calibrate did not write (no manifest.jsonl: " in err and "): calibration.json" in err
    with pytest.raises(SystemExit) as e:
        demo(["--out", str(mine), "--frames", "1"])
    assert e.value.code == 2 and "holds files simlab demo did not write" in capsys.readouterr().err
    assert sorted(p.name for p in mine.iterdir()) == ["calibration.json"]
    assert (mine / "calibration.json").read_text() == "my calibration"


@pytest.mark.parametrize("planted", ["lock", "dangling lock", "manifest"])
def test_render_refuses_a_symlinked_bookkeeping_file_and_changes_nothing_outside(tmp_path, capsys, planted):
    """Reproduction: `simlab render barrel --out rL3` with a symlinked lock exited 2 and still overwrote its target.
    Oracle: the SHA-256 of the link's target before and after (a dangling link's target is never created)."""
    import hashlib

    from colonorm.files import LOCK

    out = tmp_path / "rL3"
    out.mkdir()
    victim = tmp_path / "victim"
    if planted == "manifest":
        main(["render", str(PRESET), "--out", str(out), "--frames", "1", *TINY])
        victim.write_bytes((out / MANIFEST).read_bytes())
        (out / MANIFEST).unlink()
    elif planted == "lock":
        victim.write_bytes(b"the user's\n")
    name = MANIFEST if planted == "manifest" else LOCK
    (out / name).symlink_to(victim)
    before = hashlib.sha256(victim.read_bytes()).hexdigest() if victim.exists() else None
    with pytest.raises(SystemExit) as e:
        main(["render", str(PRESET), "--out", str(out), "--frames", "1", *TINY])
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and f"{name} is a symbolic link" in err
    assert (hashlib.sha256(victim.read_bytes()).hexdigest() if victim.exists() else None) == before


def test_a_users_file_named_like_a_temporary_survives_a_resume(tmp_path):
    """Reproduction: a user's `.0000_color.png.mydata.tmp` was deleted by the next resume for its name alone."""
    out = tmp_path / "r"
    main(["render", str(PRESET), "--out", str(out), "--frames", "1", *TINY])
    mine = out / ".0000_color.png.mydata.tmp"
    mine.write_bytes(b"the user's")
    with pytest.raises(SystemExit) as e:  # the folder now holds a file simlab did not write: refused, kept
        main(["render", str(PRESET), "--out", str(out), "--frames", "1", *TINY])
    assert e.value.code == 2 and mine.read_bytes() == b"the user's"
