"""colonorm.files: atomic writes with the user's umask, owned folders (lock + manifest), safe torch loads.

Oracles: the permission bits a plain ``open()`` gives in the same umask; a second process that holds
(or held, then died) the lock; files written by hand beside the command's own; a pickle that would
run code if it were unpickled.
"""

import json
import os
import pickle
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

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



def test_a_full_disk_names_the_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    import errno

    import colonorm.files as files

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    with pytest.raises(OSError, match=r"full.txt: cannot write \(no space left on the device\)"):
        atomic_write_bytes(tmp_path / "full.txt", b"x" * 100000)
    assert list(tmp_path.iterdir()) == []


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
    assert {r["path"] for r in lines[1:]} == {"0000_depth.tiff", "sub/x.bin", "log.jsonl"}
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

    import colonorm.files as files

    out = tmp_path / "run"
    with OwnedFolder(out, "t") as f:
        f.write_text("meta.json", "old")
        real = files.atomic_write_bytes

        def full(path, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(files, "atomic_write_bytes", full)
        with pytest.raises(OSError):
            f.write_text("meta.json", "new")
        monkeypatch.setattr(files, "atomic_write_bytes", real)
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
    (out / ".checkpoint.pt.abc123xy.tmp").write_bytes(b"half a checkpoint")  # a kill during a write leaves this
    (out / ".thesis.docx.abc123xy.tmp").write_bytes(b"not ours")
    (out / f".{MANIFEST}.q1w2e3r4.tmp").write_bytes(b"")
    with OwnedFolder(out, "colonorm train-nd") as f:
        assert f.foreign() == [".thesis.docx.abc123xy.tmp"]
    assert not (out / ".checkpoint.pt.abc123xy.tmp").exists() and not (out / f".{MANIFEST}.q1w2e3r4.tmp").exists()
    assert (out / ".thesis.docx.abc123xy.tmp").read_bytes() == b"not ours"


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
