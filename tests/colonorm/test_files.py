"""colonorm.files: atomic writes with the user's umask, owned folders (lock + manifest), safe torch loads.

Oracles: the permission bits a plain ``open()`` gives in the same umask; a second process that holds
(or held, then died) the lock; files written by hand beside the command's own; a pickle that would
run code if it were unpickled.
"""

import json
import os
import pickle
import signal
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import colonorm.files as files
from colonorm.files import (
    LOCK,
    MANIFEST,
    CheckpointError,
    FolderError,
    OwnedFolder,
    atomic_write_bytes,
    atomic_write_text,
    file_mode,
    load_torch_file,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_atomic_write_has_the_mode_plain_open_gives(tmp_path, umask_022):
    """Oracle: a file made by ``open(path, 'w')`` in the same umask (it was 0600 before: mkstemp's mode)."""
    atomic_write_text(tmp_path / "a.json", "{}")
    with open(tmp_path / "plain.json", "w") as f:
        f.write("{}")
    mode = stat.S_IMODE((tmp_path / "a.json").stat().st_mode)
    assert mode == stat.S_IMODE((tmp_path / "plain.json").stat().st_mode) == 0o644
    os.umask(0o077)
    atomic_write_text(tmp_path / "b.json", "{}")
    assert stat.S_IMODE((tmp_path / "b.json").stat().st_mode) == 0o600 == file_mode()


def test_atomic_write_errors_name_the_target(tmp_path):
    (tmp_path / "report").mkdir()
    with pytest.raises(IsADirectoryError, match="report: is a folder, expected a file name"):
        atomic_write_text(tmp_path / "report", "x")
    with pytest.raises(OSError, match="nowhere/x.json: cannot write"):
        atomic_write_text(tmp_path / "nowhere" / "x.json", "x")



def test_a_full_disk_names_the_file_and_leaves_no_temporary(tmp_path, monkeypatch, capsys):
    import errno

    import colonorm.files as files
    import colonorm.files.atomic as atomic  # where the atomic writes call os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", full)
    with pytest.raises(OSError, match=r"^\[Errno 28\] no space left on /\S* writing \S+/full.txt$"):
        atomic_write_bytes(tmp_path / "full.txt", b"x" * 100000)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(SystemExit) as e, files.one_line_errors("colonorm"):  # what a command prints: no '[Errno 28]'
        atomic_write_bytes(tmp_path / "full.txt", b"x")
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("colonorm: error: no space left on /") and err.rstrip().endswith("full.txt") and "Errno" not in err


def test_owned_folder_records_before_writing_and_refuses_others_files(tmp_path):
    out = tmp_path / "run"
    with OwnedFolder(out, "colonorm predict") as f:
        assert (out / LOCK).is_file()
        f.write_many({"0000_depth.tiff": b"d0", "sub/x.bin": b"xyz"})
        f.append_text("log.jsonl", "a\n")
        f.append_text("log.jsonl", "b\n")
        assert f.verified("0000_depth.tiff") and f.verified("sub/x.bin") and not f.verified("log.jsonl")
    assert not (out / LOCK).exists()  # released and removed
    lines = [json.loads(x) for x in (out / MANIFEST).read_text().splitlines()]
    assert lines[0]["format"] == "colonorm-lab manifest" and lines[0]["tool"] == "colonorm predict"
    assert lines[1] == {"temporaries": files.TEMP_TOKEN}  # recorded before the first file, with the records
    assert {r["path"] for r in lines[2:]} == {"0000_depth.tiff", "sub/x.bin", "log.jsonl"}
    (out / "pose.txt").write_text("the user's")
    (out / "notes").mkdir()
    with OwnedFolder(out, "colonorm predict") as f:
        assert f.foreign() == ["notes/", "pose.txt"]
        with pytest.raises(FolderError, match="holds files colonorm predict did not write: notes/, pose.txt"):
            f.refuse_foreign()
        with pytest.raises(FolderError, match="pose.txt exists and was not written by colonorm predict"):
            f.write_text("pose.txt", "ours")
        changed = (out / "0000_depth.tiff").read_bytes()
        (out / "0000_depth.tiff").write_bytes(b"changed by hand")
        assert not f.verified("0000_depth.tiff")
        with pytest.raises(FolderError, match="0000_depth.tiff changed since colonorm predict wrote it; nothing was removed"):
            f.remove_owned()
        assert (out / "sub" / "x.bin").is_file()
        (out / "0000_depth.tiff").write_bytes(changed)
        assert f.remove_owned() == 3
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "notes", "pose.txt"]
    assert (out / "pose.txt").read_text() == "the user's"


def test_manifest_records_outside_the_folder_are_refused(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "run"
    with OwnedFolder(out, "t") as f:
        f.write_bytes("a.bin", b"a")
    for bad in (str(victim), "../victim.txt", "./a.bin"):
        lines = (out / MANIFEST).read_text().splitlines()[:2]
        (out / MANIFEST).write_text("\n".join(lines + [json.dumps({"path": bad, "size": 7})]) + "\n")
        with pytest.raises(FolderError, match="not a manifest record of a file inside the folder"):
            OwnedFolder(out, "t").open()
    assert victim.read_text() == "keep me"


def test_a_failed_replace_keeps_the_earlier_record(tmp_path, monkeypatch):
    import errno

    import colonorm.files.owned as owned  # where OwnedFolder finds atomic_write_bytes

    out = tmp_path / "run"
    with OwnedFolder(out, "t") as f:
        f.write_text("meta.json", "old")
        real = owned.atomic_write_bytes

        def full(path, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(owned, "atomic_write_bytes", full)
        with pytest.raises(OSError):
            f.write_text("meta.json", "new")
        monkeypatch.setattr(owned, "atomic_write_bytes", real)
        assert f.verified("meta.json")
    with OwnedFolder(out, "t") as f:
        assert f.verified("meta.json") and (out / "meta.json").read_text() == "old"


def test_logs_and_claimed_files_get_their_hash_on_close(tmp_path):
    out = tmp_path / "run"
    with OwnedFolder(out, "t") as f:
        f.append_text("log.jsonl", "a\n")
        atomic_write_text(f.claim(out / "fig" / "x.png"), "png")
    with OwnedFolder(out, "t") as f:
        assert f.verified("log.jsonl") and f.verified("fig/x.png")
        f.append_text("log.jsonl", "b\n")
    with OwnedFolder(out, "t") as f:
        assert f.verified("log.jsonl")
        assert f.remove_owned() == 2


def test_lock_refuses_a_second_run_and_a_dead_holder_does_not_block(tmp_path):
    out = tmp_path / "busy"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from colonorm.files import OwnedFolder
        f = OwnedFolder({str(out)!r}, "simlab render").open()
        f.write_text("meta.json", "{{}}")
        print("locked", flush=True)
        time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(FolderError, match=rf"in use by another run \(pid {holder.pid} .*simlab render"):
            OwnedFolder(out, "simlab render").open()
    finally:
        holder.kill()
        holder.wait()
    assert (out / LOCK).exists()  # a killed holder leaves its lock file behind ...
    with OwnedFolder(out, "simlab render") as f:  # ... which does not block: the kernel dropped the lock
        assert f.owns("meta.json")


def test_stale_temporaries_of_own_files_are_removed_others_kept(tmp_path):
    out = tmp_path / "run"
    with OwnedFolder(out, "colonorm train-nd") as f:
        f.write_bytes("checkpoint.pt", b"ck")
    tok = files.TEMP_TOKEN  # the run's mark, recorded in the manifest
    (out / f".checkpoint.pt.{tok}abc123xy.tmp").write_bytes(b"half a checkpoint")  # a kill during a write leaves this
    (out / f".thesis.docx.{tok}abc123xy.tmp").write_bytes(b"not ours")
    (out / f".{MANIFEST}.{tok}q1w2e3r4.tmp").write_bytes(b"")
    with OwnedFolder(out, "colonorm train-nd") as f:
        assert f.foreign() == [f".thesis.docx.{tok}abc123xy.tmp"]
    assert not (out / f".checkpoint.pt.{tok}abc123xy.tmp").exists() and not (out / f".{MANIFEST}.{tok}q1w2e3r4.tmp").exists()
    assert (out / f".thesis.docx.{tok}abc123xy.tmp").read_bytes() == b"not ours"


def test_a_cut_manifest_line_is_ignored_a_foreign_manifest_refused(tmp_path):
    out = tmp_path / "run"
    with OwnedFolder(out, "t") as f:
        f.write_bytes("a.bin", b"a")
    with open(out / MANIFEST, "a") as fh:
        fh.write('{"path": "b.bin", "si')  # a crash in the middle of recording b.bin (never written)
    with OwnedFolder(out, "t") as f:
        assert f.owns("a.bin") and not f.owns("b.bin")
        f.write_bytes("c.bin", b"c")  # appending after the cut line must not glue onto it
    with OwnedFolder(out, "t") as f:
        assert f.owns("a.bin") and f.owns("c.bin") and not f.owns("b.bin")
        f.write_bytes("d.bin", b"d")
    with OwnedFolder(out, "t") as f:
        assert {"a.bin", "c.bin", "d.bin"} <= set(f.entries)
    other = tmp_path / "other"
    other.mkdir()
    (other / MANIFEST).write_text('{"files": ["everything"]}\n')
    with pytest.raises(FolderError, match="not a colonorm-lab manifest"):
        OwnedFolder(other, "t").open()


def test_a_created_folder_left_empty_is_removed(tmp_path):
    out = tmp_path / "a" / "b"
    with OwnedFolder(out, "t"):
        pass
    assert not (tmp_path / "a").exists()  # the parents it created too
    with pytest.raises(RuntimeError):
        with OwnedFolder(out, "t"):
            raise RuntimeError("the run failed before writing anything")
    assert not out.exists()
    existing = tmp_path / "mine"
    existing.mkdir()
    with OwnedFolder(existing, "t"):
        pass
    assert existing.is_dir() and not any(existing.iterdir())  # not ours to remove


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo pwned > " + str(_RunsCode.target),))


def test_load_torch_file_refuses_pickled_code_and_names_broken_files(tmp_path):
    _RunsCode.target = tmp_path / "pwned"
    evil = tmp_path / "model.pt"
    torch.save({"model": {"w": torch.zeros(1)}, "config": _RunsCode()}, evil)
    with pytest.raises(CheckpointError, match="model.pt holds pickled objects other than tensors.*posix.system.*refusing"):
        load_torch_file(evil, "model")
    assert not _RunsCode.target.exists()
    good = tmp_path / "good.pt"
    torch.save({"w": torch.ones(3), "config": json.dumps({"a": 1})}, good)
    assert torch.equal(load_torch_file(good)["w"], torch.ones(3))
    data = good.read_bytes()
    for name, content in [("empty.pt", b""), ("half.pt", data[: len(data) // 2]), ("random.pt", os.urandom(4096)),
                          ("pickle.pt", pickle.dumps({"a": 1}))]:
        (tmp_path / name).write_bytes(content)
        with pytest.raises((CheckpointError,), match=rf"checkpoint: .*{name} (is empty|is not a readable torch file)"):
            load_torch_file(tmp_path / name)
    with pytest.raises(FileNotFoundError, match="absent.pt does not exist"):
        load_torch_file(tmp_path / "absent.pt")


def test_importing_the_layer_loads_neither_torch_nor_mitsuba():
    code = "import sys, colonorm.files; print(sorted(m for m in ('torch', 'mitsuba', 'drjit') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True).stdout.strip()
    assert out == "[]"


# -- symbolic and hard links inside an owned folder --------------------------------------------------
# Oracle: the SHA-256 of the file outside the folder before and after, and which paths exist outside.


def _digest(p: Path) -> str:
    import hashlib

    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_a_symlinked_lock_is_refused_and_nothing_outside_changes(tmp_path):
    """Reproduction: the lock was opened with O_CREAT and truncated through the link, even when the run was refused."""
    victim = tmp_path / "thesis.txt"
    victim.write_text("years of work\n")
    before = _digest(victim)
    out = tmp_path / "run"
    out.mkdir()
    (out / LOCK).symlink_to(victim)
    with pytest.raises(FolderError, match=r"run/\.colonorm\.lock is a symbolic link; refusing to follow it"):
        OwnedFolder(out, "colonorm predict").open()
    assert _digest(victim) == before and (out / LOCK).is_symlink()
    (out / LOCK).unlink()
    (out / LOCK).symlink_to(tmp_path / "dangling")  # a dangling link: nothing may be created at its target
    with pytest.raises(FolderError, match=r"\.colonorm\.lock is a symbolic link"):
        OwnedFolder(out, "colonorm predict").open()
    assert not (tmp_path / "dangling").exists()


def test_a_hard_linked_lock_is_refused(tmp_path):
    victim = tmp_path / "notes.txt"
    victim.write_text("mine\n")
    out = tmp_path / "run"
    out.mkdir()
    os.link(victim, out / LOCK)
    with pytest.raises(FolderError, match=r"\.colonorm\.lock has 2 names"):
        OwnedFolder(out, "t").open()
    assert victim.read_text() == "mine\n"


def test_a_symlinked_manifest_is_refused_and_nothing_outside_changes(tmp_path):
    """Reproduction: records were appended to the link's target and the run succeeded."""
    out = tmp_path / "run"
    with OwnedFolder(out, "colonorm predict") as f:
        f.write_bytes("a.bin", b"a")
    outside = tmp_path / "elsewhere.jsonl"
    outside.write_bytes((out / MANIFEST).read_bytes())
    before = _digest(outside)
    (out / MANIFEST).unlink()
    (out / MANIFEST).symlink_to(outside)
    with pytest.raises(FolderError, match=r"run/manifest\.jsonl is a symbolic link; refusing to follow it"):
        with OwnedFolder(out, "colonorm predict") as f:
            f.write_bytes("b.bin", b"b")
    assert _digest(outside) == before and not (out / "b.bin").exists()


@pytest.mark.parametrize("planted", ["link to a file", "dangling link", "linked folder"])
def test_a_symlink_at_an_output_name_is_refused_and_nothing_outside_changes(tmp_path, planted):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "data.bin").write_bytes(b"theirs")
    out = tmp_path / "run"
    with OwnedFolder(out, "t") as f:
        f.write_bytes("keep.bin", b"k")
        f.write_bytes("sub/x.bin", b"x")
        f.write_bytes("log.txt", b"")
    name = "sub/x.bin" if planted == "linked folder" else "keep.bin"
    if planted == "linked folder":
        for p in (out / "sub").iterdir():
            p.unlink()
        (out / "sub").rmdir()
        (out / "sub").symlink_to(outside)
    else:
        (out / name).unlink()
        (out / name).symlink_to(outside / ("data.bin" if planted == "link to a file" else "new.bin"))
    before = {p.name: _digest(p) for p in outside.iterdir()}
    with OwnedFolder(out, "t") as f:
        with pytest.raises(FolderError, match="is a symbolic link; refusing to follow it"):
            f.write_bytes(name, b"ours")
        with pytest.raises(FolderError, match="is a symbolic link"):
            f.claim(name)
        (out / "log.txt").unlink()
        (out / "log.txt").symlink_to(outside / "data.bin")
        with pytest.raises(FolderError, match="log.txt is a symbolic link"):
            f.append_text("log.txt", "appended\n")
        assert not f.verified(name)
    assert {p.name: _digest(p) for p in outside.iterdir()} == before


def test_only_temporaries_of_a_recorded_run_are_removed(tmp_path):
    """Reproduction: a user's ``.0000_color.png.mydata.tmp`` was deleted by the next resume for its name alone."""
    out = tmp_path / "run"
    with OwnedFolder(out, "simlab render") as f:
        f.write_bytes("0000_color.png", b"png")
    records = [json.loads(line) for line in (out / MANIFEST).read_text().splitlines()]
    tokens = [r["temporaries"] for r in records if "temporaries" in r]
    assert len(tokens) == 1 and len(tokens[0]) == 16
    ours = out / f".0000_color.png.{tokens[0]}ab12cd34.tmp"  # what a kill in the middle of a write leaves
    ours.write_bytes(b"half a frame")
    users = [out / ".0000_color.png.mydata.tmp", out / f".0000_color.png.{'0' * 16}ab12cd34.tmp"]
    for p in users:
        p.write_bytes(b"the user's")
    with OwnedFolder(out, "simlab render") as f:
        assert f.foreign() == sorted(p.name for p in users)
    assert not ours.exists() and all(p.read_bytes() == b"the user's" for p in users)


def _signal_myself_twice():
    import signal
    import time

    for _ in range(2):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)


def test_a_forked_child_does_not_run_the_parents_interrupt_handler(capfd):
    """A DataLoader worker is forked inside the training's :class:`Interruptible`; a Ctrl-C that reaches it
    before its worker_init_fn printed a second "interrupt:" line, and a second one raised KeyboardInterrupt in it.
    Oracle: the child's exit status and what it printed; the parent still gets its own request."""
    import multiprocessing as mp

    from colonorm.files import Interruptible

    with Interruptible() as stop:
        child = mp.get_context("fork").Process(target=_signal_myself_twice)
        child.start()
        child.join(60)
        assert child.exitcode == 0 and not stop.requested
        assert "interrupt" not in capfd.readouterr().err
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.requested


@pytest.mark.parametrize("line", ["head", "record"])
def test_a_manifest_nested_too_deeply_is_one_line(tmp_path, line):
    out = tmp_path / "run"
    with OwnedFolder(out, "t") as f:
        f.write_bytes("a.bin", b"a")
    lines = (out / MANIFEST).read_text().splitlines()
    deep = "[" * 100_000 + "]" * 100_000
    lines = [deep] + lines[1:] if line == "head" else lines + [deep, lines[-1]]
    (out / MANIFEST).write_text("\n".join(lines) + "\n")
    with pytest.raises(FolderError, match="nested too deeply" if line == "head" else "is not JSON") as e:
        OwnedFolder(out, "t").open()
    assert "\n" not in str(e.value)
