"""`simlab dataset`: a pool, Ray and this process write the same bytes; a killed worker is retried;
a rerun keeps complete sequences; a spec edited between runs, another renderer or another config is
refused in one line before anything is written (``prune`` / ``overwrite`` remove only what simlab
wrote); workers stop after their frame, asked once, and die with their parent; bad specs get one line;
folds.json is colonorm's format and always matches dataset.json.

Byte comparisons cover every file of the data set except the lock files (they name the process
holding them). Three kinds of file legitimately hold timings and are compared with those removed:
``meta.json`` without ``timing_s`` (and ``git_revision``: the checkout's commit, which moves when a
commit lands between two runs), ``dataset.json`` without its ``run`` keys, and each ``manifest.jsonl``
with the size and SHA-256 of those two files masked (nothing else).
"""

import hashlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from colonorm.files import FolderError, Interrupted
from simlab import c3vd
from simlab.cli import _bare_ray_flag, main
from simlab.dataset import (
    DatasetError,
    SpecError,
    build_dataset,
    contact_sheet,
    load_spec,
    parse_spec,
    plan_jobs,
    sequence_problems,
    verify_dataset,
)

ROOT = Path(__file__).resolve().parents[2]
TINY = """\
presets = ["barrel", "enface"]
seeds = {first = 100, count = 2, test = 1}
frames = 4
resolution = [64, 48]
spp = 2
override = {render = {denoise = "off"}}
"""
NAMES = ["barrel_s100", "barrel_s101", "enface_s100", "enface_s101"]


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("spec") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def serial(spec_file, tmp_path_factory):
    """The reference: the tiny spec rendered in this process (2 presets x 2 seeds x 4 frames, 64x48, 2 spp)."""
    root = tmp_path_factory.mktemp("serial") / "data"
    result = build_dataset(load_spec(spec_file), root, workers=1, progress=False)
    return root, result


# -- comparing two data sets --------------------------------------------------------------------------


def _strip_run(x):
    if isinstance(x, dict):
        return {k: _strip_run(v) for k, v in x.items() if k != "run"}
    if isinstance(x, list):
        return [_strip_run(v) for v in x]
    return x


def _manifest(path: Path, final_state: bool):
    records = []
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if "temporaries" in r:
            continue  # each process's own random token (what lets a later run remove its temporaries)
        if r.get("path") in ("meta.json", "dataset.json"):
            r.pop("size", None)
            r.pop("sha256", None)
        records.append(r)
    if not final_state:
        return records
    state = {}
    for r in records[1:]:
        if r.get("removed"):
            state.pop(r["path"], None)
        else:
            state[r["path"]] = r
    return records[0], state


def _comparable(root: Path, rel: str, final_state: bool):
    p = root / rel
    if p.name == "meta.json":
        d = json.loads(p.read_text())
        assert "timing_s" in d and "git_revision" in d
        del d["timing_s"], d["git_revision"]
        return d
    if p.name == "dataset.json":
        return _strip_run(json.loads(p.read_text()))
    if p.name == "manifest.jsonl":
        return _manifest(p, final_state)
    return p.read_bytes()


def _files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.name != ".colonorm.lock")


def assert_same_dataset(a: Path, b: Path, final_state_manifests: frozenset = frozenset(), frames_expected: int = 16) -> None:
    """Every file of ``a`` and ``b`` is the same (timings removed, see the module docstring); manifests of the
    sequences in ``final_state_manifests`` are compared by the state they record (a retried run appends more)."""
    fa, fb = _files(a), _files(b)
    assert fa == fb
    differ = [f for f in fa if _comparable(a, f, f.split("/")[0] in final_state_manifests)
              != _comparable(b, f, f.split("/")[0] in final_state_manifests)]
    assert not differ, differ
    frames = [f for f in fa if f.endswith("_color.png")]
    assert len(frames) == frames_expected  # the comparison saw every frame


def _dataset_json(root: Path) -> dict:
    return json.loads((root / "dataset.json").read_text())


# -- the reference run ---------------------------------------------------------------------------------


def test_serial_run_writes_every_sequence_folds_and_contact_sheets(serial):
    root, result = serial
    assert list(result.sequences) == NAMES and result.rendered == 4 and result.kept == 0 and result.frames_rendered == 16
    assert sorted(p.name for p in root.iterdir()) == sorted(NAMES + ["contact_sheets", "dataset.json", "folds.json",
                                                                     "manifest.jsonl"])
    for name in NAMES:
        assert sequence_problems(root / name) == []
        meta = json.loads((root / name / "meta.json").read_text())
        assert meta["seed"] == int(name.split("_s")[1]) and meta["n_frames"] == 4
        assert meta["config"]["camera"]["width"] == 64 and meta["config"]["render"]["spp"] == 2
    doc = _dataset_json(root)
    assert doc["complete"] and [s["name"] for s in doc["sequences"]] == NAMES
    assert {s["name"]: s["split"] for s in doc["sequences"]} == {n: "test" if n.endswith("101") else "train" for n in NAMES}
    assert all(s["run"]["attempts"] == 1 and s["run"]["frames_rendered"] == 4 for s in doc["sequences"])
    assert doc["versions"]["mitsuba"].startswith("3.") and doc["run"]["mode"] == "serial"
    for s in doc["sequences"]:  # what rendered it, as its meta.json says; spp 2: its bytes depend on no thread count
        versions = json.loads((root / s["name"] / "meta.json").read_text())["versions"]
        assert s["rendered_by"] == {k: versions[k] for k in ("simlab", "mitsuba", "drjit", "variant")}
        assert s["drjit_threads"] is None and s["run"]["threads"] == doc["run"]["threads_per_worker"]
    spec = doc["spec"]
    assert doc["spec_sha256"] == hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()
    assert verify_dataset(root) == []
    # the root manifest lists each sequence as a sub-folder of simlab render's, and the files it wrote itself
    records = [json.loads(line) for line in (root / "manifest.jsonl").read_text().splitlines()]
    assert records[0]["tool"] == "simlab dataset"
    assert [r["path"] for r in records if r.get("folder") == "simlab render"] == NAMES
    assert json.loads((root / NAMES[0] / "manifest.jsonl").read_text().splitlines()[0])["tool"] == "simlab render"


def test_render_strip_is_recorded_in_the_sequence_manifest(serial, tmp_path):
    """Oracle: the contact sheet of the same sequence (one picture function), and the manifest's hash of the file.
    (tests/simlab/test_sequence.py::test_render_writes_its_strip runs it through ``simlab render``, slow.)"""
    import hashlib
    import shutil

    from simlab.cli import write_sequence_strip
    from simlab.dataset import contact_sheet

    root, _ = serial
    seq = tmp_path / "barrel_s100"
    shutil.copytree(root / "barrel_s100", seq)
    path = write_sequence_strip(seq)
    assert path == seq / "strip.png" and path.read_bytes() == contact_sheet(root / "barrel_s100")
    records = [json.loads(line) for line in (seq / "manifest.jsonl").read_text().splitlines()]
    sealed = [r for r in records if r.get("path") == "strip.png" and "sha256" in r]
    assert sealed[-1]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_contact_sheet_holds_the_frames(serial):
    """Oracle: each frame's own files, and the colour bar's width from colonorm.layout.drawing at that height."""
    import cv2
    from matplotlib import colormaps

    from colonorm.layout import drawing as pic

    root, _ = serial
    img = cv2.imread(str(root / "contact_sheets" / "barrel_s100.png"), cv2.IMREAD_COLOR)[..., ::-1]
    bar = pic.depth_bar(48, pic.lut(colormaps[pic.DEPTH_CMAP]), 10.0).shape[1]
    # 4 frames (rows) x RGB | depth, its colour bar | normals | occlusion | specular
    assert img.shape == (4 * 48, 5 * 64 + bar, 3)
    for row, i in enumerate((0, 1, 2, 3)):
        frame = c3vd.read_frame(root / "barrel_s100", i)
        rows = img[row * 48:(row + 1) * 48]
        assert (rows[24:, :64] == frame["rgb"][24:]).all()  # below the label, the RGB tile is the frame itself
        occ = rows[:, 3 * 64 + bar:4 * 64 + bar, 0]
        assert ((occ[24:] > 0) == frame["occlusion"][24:]).all()
        spec = rows[:, -64:, 0]
        assert ((spec[24:] > 0) == frame["specular"][24:]).all()


def test_folds_are_disjoint_by_view_type_and_colonorm_reads_them(serial):
    from colonorm.data.folds import Folds, find_sequences, load_folds

    root, _ = serial
    folds = load_folds(root / "folds.json")
    assert folds.k == 1 and folds.test[0] == ("barrel_s101", "enface_s101")
    assert folds.train[0] == ("barrel_s100", "enface_s100")
    assert list(folds.sequences) == find_sequences(root)  # colonorm's own discovery finds the same sequences
    raw = json.loads((root / "folds.json").read_text())
    assert {k: v for k, v in raw.items() if k != "written_by"} == Folds.from_dict(raw).to_dict() | {"rule": raw["rule"]}
    doc = _dataset_json(root)
    for view in ("barrel", "enface"):
        seeds = {split: {s["seed"] for s in doc["sequences"] if s["view_type"] == view and s["split"] == split}
                 for split in ("train", "test")}
        assert seeds == {"train": {100}, "test": {101}}


# -- the same bytes, however produced -----------------------------------------------------------------


def test_pool_of_two_workers_writes_the_serial_bytes(serial, spec_file, tmp_path):
    root = tmp_path / "pool"
    result = build_dataset(load_spec(spec_file), root, workers=2, progress=False)
    assert result.mode == "pool" and result.rendered == 4
    doc = _dataset_json(root)
    assert doc["run"]["threads_per_worker"] >= 1 and doc["run"]["workers"] == 2
    assert len({s["run"]["worker"] for s in doc["sequences"]}) == 2  # both workers rendered
    assert_same_dataset(serial[0], root)
    assert verify_dataset(root) == []


def test_ray_tasks_write_the_serial_bytes(serial, spec_file, tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    try:
        root = tmp_path / "ray"
        result = build_dataset(load_spec(spec_file), root, ray="default", progress=False)
    finally:
        ray.shutdown()
    assert result.mode == "ray" and result.rendered == 4
    assert _dataset_json(root)["run"]["ray_version"] == ray.__version__
    assert_same_dataset(serial[0], root)
    assert verify_dataset(root) == []


# -- a worker killed mid-sequence ------------------------------------------------------------------------


def _kill_when_rendering(seq: Path, frame: int, done: threading.Event, killed: list) -> None:
    """SIGKILL the process rendering ``seq`` once its manifest records frame ``frame`` (mid-sequence)."""
    target = f'"path": "{frame:04d}_color.png"'
    deadline = time.monotonic() + 120
    while not done.is_set() and time.monotonic() < deadline:
        try:
            if target in (seq / "manifest.jsonl").read_text():
                pid = int((seq / ".colonorm.lock").read_text().split()[1])
                if pid != os.getpid():
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                return
        except (OSError, ValueError, IndexError):
            pass
        time.sleep(0.002)


def _run_with_a_kill(spec_file, root, victim, **kw):
    done, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_when_rendering, args=(root / victim, 1, done, killed), daemon=True)
    killer.start()
    try:
        result = build_dataset(load_spec(spec_file), root, progress=False, **kw)
    finally:
        done.set()
        killer.join()
    return result, killed


def _check_killed_run(serial_root, root, victim, killed):
    assert len(killed) == 1
    seqs = {s["name"]: s for s in _dataset_json(root)["sequences"]}
    assert seqs[victim]["run"]["attempts"] == 2
    assert seqs[victim]["run"]["frames_resumed"] >= 1  # the retry kept the frames written before the kill
    assert seqs[victim]["run"]["frames_rendered"] + seqs[victim]["run"]["frames_resumed"] == 4
    assert all(s["run"]["attempts"] == 1 for n, s in seqs.items() if n != victim)
    assert verify_dataset(root) == []
    assert_same_dataset(serial_root, root, final_state_manifests=frozenset({victim}))


def test_a_worker_killed_mid_sequence_is_retried_and_the_dataset_verifies(serial, spec_file, tmp_path):
    root = tmp_path / "killed"
    _, killed = _run_with_a_kill(spec_file, root, "enface_s100", workers=2)
    seqs = {s["name"]: s for s in _dataset_json(root)["sequences"]}
    assert "killed by signal 9" in seqs["enface_s100"]["run"]["last_error"]
    _check_killed_run(serial[0], root, "enface_s100", killed)


@pytest.mark.slow
def test_a_ray_worker_killed_mid_sequence_is_retried(serial, spec_file, tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    try:
        root = tmp_path / "ray_killed"
        _, killed = _run_with_a_kill(spec_file, root, "barrel_s101", ray="default")
    finally:
        ray.shutdown()
    _check_killed_run(serial[0], root, "barrel_s101", killed)


# -- resume -------------------------------------------------------------------------------------------------


def _stats(root: Path) -> dict:
    return {f: ((root / f).stat().st_mtime_ns, (root / f).stat().st_ino) for f in _files(root)}


def test_rerun_keeps_complete_sequences_and_renders_only_what_is_missing(serial, spec_file, tmp_path):
    root = tmp_path / "resumed"
    shutil.copytree(serial[0], root)
    (root / "enface_s101" / "0002_depth.tiff").unlink()  # one file of one frame lost
    before = _stats(root)
    result = build_dataset(load_spec(spec_file), root, workers=1, progress=False)
    assert result.rendered == 1 and result.kept == 3 and result.frames_rendered == 1
    seqs = {s["name"]: s for s in _dataset_json(root)["sequences"]}
    assert seqs["enface_s101"]["run"]["frames_rendered"] == 1 and seqs["enface_s101"]["run"]["frames_resumed"] == 3
    assert all(seqs[n]["run"]["attempts"] == 0 for n in NAMES if n != "enface_s101")
    after = _stats(root)
    changed = {f for f in before if before[f] != after.get(f)}
    for name in ("barrel_s100", "barrel_s101", "enface_s100"):  # complete sequences: not a file touched
        assert not {f for f in changed if f.startswith(name + "/")}
    assert "contact_sheets/barrel_s100.png" not in changed and "folds.json" not in changed
    # in the damaged sequence only the frame that was missing (and the per-sequence files) were written again
    frames = {f for f in changed if f.startswith("enface_s101/") and f.split("/")[1][:4].isdigit()}
    assert frames == {f"enface_s101/{c3vd.frame_name(2, k)}" for k in c3vd.FRAME_FILES} - {"enface_s101/0002_depth.tiff"}
    assert (root / "enface_s101" / "0002_depth.tiff").read_bytes() == (serial[0] / "enface_s101" / "0002_depth.tiff").read_bytes()
    # the dataset's manifest recorded dataset.json once more: compared by the state it records
    assert_same_dataset(serial[0], root, final_state_manifests=frozenset({"enface_s101", "manifest.jsonl"}))

    # and a run with nothing left to do renders nothing and changes no file but dataset.json (and the manifest's record of it)
    before = _stats(root)
    result = build_dataset(load_spec(spec_file), root, workers=1, progress=False)
    assert result.rendered == 0 and result.kept == 4 and result.frames_rendered == 0
    after = _stats(root)
    assert {f for f in before if before[f] != after[f]} == {"dataset.json", "manifest.jsonl"}


def test_cli_rerun_reports_what_it_kept(serial, spec_file, tmp_path, capsys):
    root = tmp_path / "cli"
    shutil.copytree(serial[0], root)
    main(["dataset", str(spec_file), "--out", str(root), "--workers", "1", "--no-progress"])
    out = capsys.readouterr().out
    assert "4 sequences (2 train, 2 test): 0 rendered (0 frames), 4 already complete" in out


# -- seeds that cannot be planned --------------------------------------------------------------------------


def test_unplannable_seeds_are_replaced_by_seed_plus_the_span(tmp_path):
    from simlab.colon import build_colon
    from simlab.trajectory import make_trajectory

    # a clearance of 8 mm that some barrel colons do not allow (seeds first = 11, count = 3: W = 3)
    spec = parse_spec({"presets": ["barrel"], "seeds": {"first": 11, "count": 3, "test": 1}, "frames": 2,
                       "resolution": [32, 24], "spp": 1,
                       "override": {"render": {"denoise": "off"},
                                    "trajectory": {"clearance_mm": 8.0, "enface_distance_mm": [9.0, 40.0]}}})

    def plannable(seed):  # the reference: simlab's planners themselves
        cfg = plan_jobs(spec, tmp_path)[0].cfg
        try:
            make_trajectory(cfg.trajectory, build_colon(cfg.colon, seed), seed)
            return True
        except ValueError:
            return False

    expected = {}
    for slot in (11, 12, 13):
        seed = slot
        while not plannable(seed):
            seed += 3
        expected[slot] = seed
    assert expected != {11: 11, 12: 12, 13: 13}, "pick a config where a seed cannot be planned"

    result = build_dataset(spec, tmp_path / "data", workers=1, progress=False)
    doc = _dataset_json(tmp_path / "data")
    got = {s["seed"] - 3 * len(s["replaces"]): s["seed"] for s in doc["sequences"]}
    assert got == expected
    assert result.test == (f"barrel_s{expected[13]}",)
    assert {e["seed"] for e in doc["unplannable"]} == {s for slot, seed in expected.items() for s in range(slot, seed, 3)}
    train_seeds = {s["seed"] for s in doc["sequences"] if s["split"] == "train"}
    test_seeds = {s["seed"] for s in doc["sequences"] if s["split"] == "test"}
    assert not train_seeds & test_seeds and not (train_seeds | test_seeds) & {e["seed"] for e in doc["unplannable"]}
    assert verify_dataset(tmp_path / "data") == []
    assert not any((tmp_path / "data" / f"barrel_s{e['seed']}").exists() for e in doc["unplannable"])


# -- the spec ---------------------------------------------------------------------------------------------


def test_sweeps_make_one_sequence_per_combination(tmp_path):
    spec = parse_spec({"presets": ["barrel", "transition"], "seeds": {"train": ["100-101"], "test": [200]}, "frames": 9,
                       "resolution": [80, 64], "sweep": {"mu": [1.0, 2.8], "camera_model": ["pinhole", "omni"],
                                                          "light_offset_mm": [[0, 0, 0], [3.5, 0, 0]]}})
    jobs = plan_jobs(spec, tmp_path)
    assert len(jobs) == 2 * 3 * 8 and len({j.name for j in jobs}) == len(jobs)
    j = next(j for j in jobs if j.name == "transition_s200_mu2.8_off3.5_0_0_omni")
    assert j.split == "test" and j.cfg.light.mu == 2.8 and j.cfg.camera.model == "omni"
    assert j.cfg.light.offset_mm == (3.5, 0.0, 0.0) and j.cfg.seed == 200 and j.cfg.trajectory.n_frames == 9
    assert j.cfg.trajectory.transition_frames == 3  # a third of the frames turn, as simset and the demo do
    assert (j.cfg.camera.width, j.cfg.camera.height) == (80, 64)
    assert spec.seed_stride == 101


def test_bare_ray_flag_means_rays_default():
    assert _bare_ray_flag(["dataset", "s.toml", "--out", "x", "--ray"])[-2:] == ["--ray", "default"]
    assert _bare_ray_flag(["dataset", "s.toml", "--ray", "--out", "x"])[2:4] == ["--ray", "default"]
    assert _bare_ray_flag(["dataset", "s.toml", "--ray", "auto"])[-2:] == ["--ray", "auto"]
    assert _bare_ray_flag(["render", "--ray"]) == ["render", "--ray"]


def _replace_line(key: str, line: str | None) -> str:
    lines = [ln for ln in TINY.splitlines() if not ln.startswith(key + " ")]
    return "\n".join(lines + ([line] if line else [])) + "\n"


@pytest.mark.parametrize(
    "text, message",
    [
        (_replace_line("presets", 'presets = ["barel"]'), "tiny.toml: presets[0]: unknown preset 'barel' (known: barrel, c3vd_like, clinical_like, enface, transition"),
        (_replace_line("presets", 'presets = ["barrel", "barrel"]'), "presets[1]: 'barrel': a second preset named 'barrel'"),
        (_replace_line("presets", 'presets = ["nowhere/x.toml"]'), "presets[0]: 'nowhere/x.toml': no such preset file"),
        (_replace_line("seeds", 'seeds = {train = [100, "101-103"], test = [102, 200]}'),
         "seeds: expected disjoint train and test seeds, got 102 in both"),
        (_replace_line("seeds", 'seeds = {train = ["9-3"], test = [1]}'),
         "seeds.train[0]: expected a seed (an integer >= 0) or a range 'A-B' with A <= B, got '9-3'"),
        (_replace_line("seeds", 'seeds = {first = 100, count = 4, test = 4}'), "seeds.test: expected an integer in 1..3"),
        (_replace_line("seeds", 'seeds = {first = -1, count = 4, test = 1}'), "seeds.first: expected a seed (an integer >= 0), got -1"),
        (_replace_line("seeds", 'seeds = {first = 100, count = 4}'), "seeds.test: missing"),
        (_replace_line("seeds", 'seeds = {train = [1, 1], test = [2]}'), "seeds.train: expected each seed once, got 1 more than once"),
        (_replace_line("seeds", None), "seeds: missing"),
        (_replace_line("frames", 'framez = 3'), "framez: unknown key (known keys: name, presets, seeds, frames"),
        (_replace_line("frames", 'frames = 0'), "frames: expected an integer >= 1, got 0"),
        (_replace_line("resolution", 'resolution = [64]'), "resolution: expected [width, height] in pixels, got [64]"),
        (TINY + 'sweep = {gamma = [1.0]}\n', "sweep.gamma: unknown key (known keys: mu, light_offset_mm, camera_model)"),
        (TINY + 'sweep = {mu = [-1.0]}\n', "preset barrel_mu-1: light.mu: expected a finite value >= 0, got -1.0"),
        (TINY + 'sweep = {camera_model = ["omni"]}\n', "preset barrel_omni: camera.width: the omni calibration is 1350x1080"),
        (TINY + 'sweep = {mu = [1.0, 1.0]}\n', "sweep.mu: expected distinct values"),
        (_replace_line("override", 'override = {render = {spp = 4}}'), "override.render.spp: also set by spp; set it in one place"),
        (_replace_line("override", 'override = {render = {sppp = 4}}'), "preset barrel: render.sppp: unknown key"),
        (_replace_line("override", 'override = {lights = {mu = 1.0}}'), "override.lights: unknown section"),
        (_replace_line("override", 'override = {bubbles = {radius_mm = [0.0, 1.0]}}'),
         "preset barrel: bubbles.radius_mm: expected (min, max) with 0 < min <= max <= 20 mm, got (0.0, 1.0)"),
        ("presets = [\n", "tiny.toml: invalid TOML"),
    ],
)
def test_bad_specs_are_one_line_errors(tmp_path, capsys, text, message):
    spec = tmp_path / "tiny.toml"
    spec.write_text(text)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["dataset", str(spec), "--out", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("simlab: error: ") and "\n" not in err, err
    assert message in err, err
    assert not out.exists()


def test_bad_outputs_and_options_are_one_line_errors(spec_file, tmp_path, capsys):
    def error(*args):
        with pytest.raises(SystemExit) as e:
            main(["dataset", *args])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("simlab: error: ") and "\n" not in err, err
        return err

    user = tmp_path / "users"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    assert "holds files simlab dataset did not write" in error(str(spec_file), "--out", str(user), "--workers", "1")
    assert sorted(p.name for p in user.iterdir()) == ["notes.txt"] and (user / "notes.txt").read_text() == "mine"
    assert "workers: not used with --ray" in error(str(spec_file), "--out", str(tmp_path / "x"), "--workers", "2", "--ray")
    assert f"spec: {tmp_path / 'nope.toml'} does not exist" in error(str(tmp_path / "nope.toml"), "--out", str(tmp_path / "y"))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_spec_errors_name_the_key_in_parse_spec():
    with pytest.raises(SpecError, match=r"^seeds: expected either first, count and test, or train and test"):
        parse_spec({"presets": ["barrel"], "seeds": {"first": 1, "train": [2]}})


def test_simlab_dataset_imports_neither_torch_nor_colonorm_data():
    code = ("import sys, simlab.cli, simlab.dataset\n"
            "from simlab.dataset import load_spec, plan_jobs, folds_dict\n"
            "print(sorted(m for m in ('torch', 'colonorm.data', 'kornia') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.fixture(scope="module")
def long_spec(tmp_path_factory):
    """The tiny spec with 24 frames a sequence, and its serial render: enough work (about 100 frames) that a
    signal sent after the first frame cannot arrive after the last one, even on a loaded machine (with 4
    frames the whole set rendered in about a second, and a starved test could signal a finished run)."""
    path = tmp_path_factory.mktemp("long_spec") / "long.toml"
    path.write_text(_replace_line("frames", "frames = 24"))
    root = tmp_path_factory.mktemp("long_serial") / "data"
    build_dataset(load_spec(path), root, workers=1, progress=False)
    return path, root


@pytest.mark.slow
@pytest.mark.parametrize("to", ["parent", "group"])
def test_sigterm_stops_the_workers_at_a_frame_boundary_and_a_rerun_finishes(long_spec, tmp_path, to):
    """SIGTERM to the command, or to its whole process group (as a job scheduler sends it): each worker is
    asked once and stops after its frame (a second signal would interrupt the frame: the worker would die)."""
    spec_file, serial_root = long_spec
    root = tmp_path / "stopped"
    cmd = [sys.executable, "-m", "simlab.cli", "dataset", str(spec_file), "--out", str(root), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # its own process group, which the test may signal
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:  # stop once the first frames are written
        if any('"0000_color.png"' in p.read_text() for p in root.glob("*/manifest.jsonl")):
            break
        time.sleep(0.01)
    if to == "parent":
        proc.send_signal(signal.SIGTERM)
    else:
        os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "simlab: interrupted: " in err and "run the same command again" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    doc = _dataset_json(root)
    assert not doc["complete"] and "interrupted" in doc["counts"]["by_status"]
    stopped = [s for s in doc["sequences"] if s["status"] == "interrupted"]
    assert stopped and all("interrupted after" in s["error"] or s["error"] == "stopped before it started" for s in stopped)
    result = build_dataset(load_spec(spec_file), root, workers=2, progress=False)
    assert result.kept + result.rendered == 4
    assert verify_dataset(root) == []
    assert_same_dataset(serial_root, root, final_state_manifests=frozenset(NAMES + ["manifest.jsonl"]), frames_expected=96)


# -- threads: the same bytes in every mode ------------------------------------------------------------


def test_render_threads_depend_on_spp_not_on_the_mode():
    from simlab.dataset import render_threads, with_run

    # (spp, --threads, the mode's count) -> (threads it renders with, the count its bytes depend on)
    assert render_threads(2, None, 8) == (8, None)  # a power of two: any count, the same bytes
    assert render_threads(1, None, 1) == (1, None)
    assert render_threads(16, 3, 8) == (3, None)
    assert render_threads(3, None, 8) == (1, 1)  # otherwise one thread, in every mode
    assert render_threads(5, None, 1) == (1, 1)
    assert render_threads(3, 4, 8) == (4, 4)  # the user's count, recorded
    spec = parse_spec({"presets": ["barrel"], "seeds": {"first": 1, "count": 2, "test": 1}, "spp": 3})
    jobs = plan_jobs(spec, Path("/nowhere"))
    for mode_threads in (16, 8, 1):  # serial on 16 cores, a pool of 2, Ray
        assert {(j.threads, j.pinned_threads) for j in (with_run(j, None, mode_threads) for j in jobs)} == {(1, 1)}


def test_a_rerun_with_another_thread_count_for_a_non_power_of_two_spp_is_refused(tmp_path):
    spec = parse_spec({"presets": ["barrel"], "seeds": {"first": 100, "count": 2, "test": 1}, "frames": 1,
                       "resolution": [32, 24], "spp": 3, "override": {"render": {"denoise": "off"}}})
    root = tmp_path / "spp3"
    build_dataset(spec, root, workers=1, progress=False)
    assert [(s["drjit_threads"], s["run"]["threads"]) for s in _dataset_json(root)["sequences"]] == [(1, 1), (1, 1)]
    before = _stats(root)
    with pytest.raises(DatasetError) as e:
        build_dataset(spec, root, workers=1, threads=2, progress=False)
    assert ("barrel_s100: rendered with 1 drjit thread (spp 3: its bytes depend on the count), this run uses 2 "
            "(--threads 1 keeps it)") in _error_line(e)
    assert _stats(root) == before
    result = build_dataset(spec, root, workers=1, threads=1, progress=False)
    assert result.kept == 2 and result.rendered == 0


def test_oidn_runs_with_the_workers_threads_and_denoises_the_same():
    pyoidn = pytest.importorskip("pyoidn")
    import numpy as np

    from simlab.dataset import set_threads
    from simlab.render import denoise_oidn, oidn_device_threads, set_oidn_threads

    rng = np.random.default_rng(0)
    color, albedo = (rng.random((24, 32, 3)) * 2).astype(np.float32), rng.random((24, 32, 3)).astype(np.float32)
    normals = (rng.random((24, 32, 3)) * 2 - 1).astype(np.float32)
    reference = np.maximum(pyoidn.denoise(color, albedo, normals, hdr=True, quality="high"), 0)  # the library's own call
    before = set_oidn_threads(None)
    old = set_threads(1)
    try:
        assert oidn_device_threads() == 1  # as OIDN itself reports it
        assert (denoise_oidn(color, albedo, normals) == reference).all()
    finally:
        set_threads(old)
        set_oidn_threads(before)
    assert (denoise_oidn(color, albedo, normals) == reference).all()


# -- a spec edited between runs, another renderer, another config ----------------------------------------


def _error_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text, text
    return text


def test_sequences_the_spec_no_longer_names_are_refused_then_pruned(serial, tmp_path):
    root = tmp_path / "edited"
    shutil.copytree(serial[0], root)
    spec_path = tmp_path / "barrel_only.toml"
    spec_path.write_text(_replace_line("presets", 'presets = ["barrel"]'))
    before = _stats(root)
    with pytest.raises(DatasetError) as e:
        build_dataset(load_spec(spec_path), root, workers=1, progress=False)
    assert "holds 2 sequences the spec does not name (enface_s100, enface_s101); pass --prune" in _error_line(e)
    assert _stats(root) == before  # nothing written, nothing removed

    result = build_dataset(load_spec(spec_path), root, workers=1, progress=False, prune=True)
    assert result.rendered == 0 and result.kept == 2 and result.sequences == ("barrel_s100", "barrel_s101")
    assert sorted(p.name for p in root.iterdir()) == ["barrel_s100", "barrel_s101", "contact_sheets", "dataset.json",
                                                      "folds.json", "manifest.jsonl"]
    assert sorted(p.name for p in (root / "contact_sheets").iterdir()) == ["barrel_s100.png", "barrel_s101.png"]
    folds = json.loads((root / "folds.json").read_text())["folds"][0]
    assert (folds["train"], folds["test"]) == (["barrel_s100"], ["barrel_s101"])
    assert [s["name"] for s in _dataset_json(root)["sequences"]] == ["barrel_s100", "barrel_s101"]
    assert verify_dataset(root) == []
    for name in ("barrel_s100", "barrel_s101"):  # the kept sequences are the serial run's, file for file
        assert all(_comparable(root, f, False) == _comparable(serial[0], f, False)
                   for f in _files(serial[0]) if f.startswith(name + "/"))


def test_prune_keeps_a_sequence_folder_holding_a_users_file(serial, tmp_path):
    root = tmp_path / "users"
    shutil.copytree(serial[0], root)
    (root / "enface_s100" / "notes.txt").write_text("mine")
    spec_path = tmp_path / "barrel_only.toml"
    spec_path.write_text(_replace_line("presets", 'presets = ["barrel"]'))
    before = _stats(root)
    with pytest.raises(FolderError) as e:
        build_dataset(load_spec(spec_path), root, workers=1, progress=False, prune=True)
    assert "enface_s100/ holds files simlab render did not write (notes.txt); move them out first" in _error_line(e)
    assert _stats(root) == before and (root / "enface_s100" / "notes.txt").read_text() == "mine"


def test_another_config_is_refused_then_overwritten(serial, tmp_path):
    root = tmp_path / "changed"
    shutil.copytree(serial[0], root)
    spec_path = tmp_path / "cheaper.toml"  # barrel only, 2 frames at 1 spp: every kept name, another config
    spec_path.write_text(_replace_line("presets", 'presets = ["barrel"]').replace("frames = 4", "frames = 2")
                         .replace("spp = 2", "spp = 1"))
    before = _stats(root)
    with pytest.raises(DatasetError) as e:
        build_dataset(load_spec(spec_path), root, workers=1, progress=False, prune=True)
    line = _error_line(e)
    assert "holds 2 sequences this run would not keep or resume (barrel_s100: another config (" in line
    assert "pass --overwrite to render them again" in line and "--prune" not in line  # prune was given
    assert _stats(root) == before

    result = build_dataset(load_spec(spec_path), root, workers=1, progress=False, prune=True, overwrite=True)
    assert result.rendered == 2 and result.kept == 0 and result.frames_rendered == 4
    assert verify_dataset(root) == []
    fresh = tmp_path / "fresh"  # the reference: the same spec rendered into an empty folder
    build_dataset(load_spec(spec_path), fresh, workers=1, progress=False)
    files = [f for f in _files(fresh) if f.split("/")[0].startswith("barrel_")]
    assert files == [f for f in _files(root) if f.split("/")[0].startswith("barrel_")] and len(files) > 8
    # the overwritten folders' manifests record the removal first: compared by the state they record
    assert all(_comparable(root, f, True) == _comparable(fresh, f, True) for f in files)
    assert _comparable(root, "dataset.json", False) == _comparable(fresh, "dataset.json", False)


def test_a_sequence_of_another_variant_is_refused(serial, spec_file, tmp_path):
    from colonorm.files import OwnedFolder

    root = tmp_path / "variant"
    shutil.copytree(serial[0], root)
    here = _dataset_json(root)["versions"]["variant"]
    other = "cuda_ad_rgb" if here.startswith("llvm") else "llvm_ad_rgb"
    with OwnedFolder(root / "barrel_s101", "simlab render") as folder:  # as simlab render writes it on another machine
        meta = json.loads((root / "barrel_s101" / "meta.json").read_text())
        meta["versions"]["variant"] = other
        folder.write_text("meta.json", json.dumps(meta, indent=2))
    before = _stats(root)
    with pytest.raises(DatasetError) as e:
        build_dataset(load_spec(spec_file), root, workers=1, progress=False)
    line = _error_line(e)
    assert (f"holds 1 sequence this run would not keep or resume (barrel_s101: rendered with variant {other}, this run "
            f"renders with variant {here}); pass --overwrite") in line
    assert _stats(root) == before


def test_a_worker_refuses_a_job_for_another_renderer(tmp_path):
    import importlib.metadata as md

    from simlab.dataset import render_variant, run_job, with_run

    spec = parse_spec({"presets": ["barrel"], "seeds": {"first": 1, "count": 2, "test": 1}, "frames": 1,
                       "resolution": [16, 12], "spp": 1})
    job = with_run(plan_jobs(spec, tmp_path)[0], None, 1,
                   (("variant", "no_such_variant"), ("mitsuba", "0.0.1"), ("drjit", md.version("drjit"))))
    res = run_job(job)
    assert res["status"] == "failed" and res["retry"] is False
    assert f"renders with variant {render_variant()}, mitsuba {md.version('mitsuba')}, the data set with" in res["error"]
    assert "the data set with variant no_such_variant, mitsuba 0.0.1" in res["error"]
    assert not Path(job.path).exists()


def test_folds_json_matches_dataset_json_from_the_start_of_a_run(serial, tmp_path, monkeypatch):
    from simlab.dataset import runners

    root = tmp_path / "more"
    shutil.copytree(serial[0], root)
    spec_path = tmp_path / "three.toml"  # 100 and 101 train, 102 held out: 101 moves from test to train
    spec_path.write_text(_replace_line("seeds", "seeds = {first = 100, count = 3, test = 1}"))
    seen = []

    def stop_at_once(job, *_):  # in place of rendering: what ROOT says while the first new sequence is dispatched
        seen.append((json.loads((root / "folds.json").read_text()), _dataset_json(root)))
        return {"name": job.name, "status": "interrupted", "error": "stopped for the test"}

    monkeypatch.setattr(runners, "run_job", stop_at_once)  # what the serial runner calls
    with pytest.raises(Interrupted):
        build_dataset(load_spec(spec_path), root, workers=1, progress=False)
    seen.append((json.loads((root / "folds.json").read_text()), _dataset_json(root)))
    for folds, doc in seen:
        splits = {s["name"]: s["split"] for s in doc["sequences"]}
        assert folds["folds"][0]["test"] == sorted(n for n, s in splits.items() if s == "test") == ["barrel_s102", "enface_s102"]
        assert folds["folds"][0]["train"] == sorted(n for n, s in splits.items() if s == "train")
        assert len(splits) == 6 and not doc["complete"]


def test_verify_reports_a_sequence_folder_dataset_json_does_not_list(serial, tmp_path):
    from colonorm.files import OwnedFolder

    root = tmp_path / "extra"
    shutil.copytree(serial[0], root)
    with OwnedFolder(root, "simlab dataset") as folder:
        folder.own_subfolder("barrel_s999", "simlab render")
    shutil.copytree(root / "barrel_s100", root / "barrel_s999")
    assert verify_dataset(root) == ["barrel_s999: a sequence folder dataset.json does not list (rerun with --prune)"]


def test_a_negative_zero_in_a_sweep_names_the_same_sequence(tmp_path):
    for sweep in ({"light_offset_mm": [[0, 0, 0], [-0.0, 0, 0]]}, {"mu": [0.0, -0.0]}):
        with pytest.raises(SpecError, match=r"expected distinct values"):
            parse_spec({"presets": ["barrel"], "seeds": {"first": 1, "count": 2, "test": 1}, "sweep": sweep})
    spec = parse_spec({"presets": ["barrel"], "seeds": {"first": 1, "count": 2, "test": 1},
                       "sweep": {"light_offset_mm": [[-0.0, 0, -0.0]], "mu": [-0.0]}})
    job = plan_jobs(spec, tmp_path)[0]
    assert job.name == "barrel_s1_mu0_off0_0_0"
    assert all(math.copysign(1.0, c) == 1.0 for c in (*job.cfg.light.offset_mm, job.cfg.light.mu))


# -- Ray that cannot start; workers that do not exit ------------------------------------------------------


def test_ray_missing_leaves_no_folder(spec_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    root = tmp_path / "ray"
    with pytest.raises(DatasetError, match=r"^ray: --ray needs the ray package"):
        build_dataset(load_spec(spec_file), root, ray="default", progress=False)
    assert not root.exists()
    with pytest.raises(SystemExit) as e:
        main(["dataset", str(spec_file), "--out", str(root), "--ray"])
    assert e.value.code == 2 and capsys.readouterr().err.startswith("simlab: error: ray: --ray needs the ray package")
    assert not root.exists()


def test_a_worker_that_does_not_exit_is_killed():
    from simlab.dataset.runners import _PoolRunner

    runner = _PoolRunner(1)
    runner.join_s = 0.5
    slot = runner.slots[0] = runner._start(0)
    proc = slot["proc"]
    try:
        os.kill(proc.pid, signal.SIGSTOP)  # a stopped process heeds neither the None message nor SIGTERM
        runner.close()
        assert proc.exitcode == -signal.SIGKILL
    finally:
        if proc.is_alive():
            proc.kill()


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_worker_dies_with_its_sigkilled_parent(tmp_path):
    child = ("import os, time\nfrom simlab.dataset import die_with_parent\ndie_with_parent(os.getppid())\n"
             "print('ready', flush=True)\ntime.sleep(120)\n")
    parent = ("import subprocess, sys, time\n"
              f"p = subprocess.Popen([sys.executable, '-c', {child!r}], stdout=subprocess.PIPE, text=True)\n"
              "assert p.stdout.readline().strip() == 'ready'\nprint(p.pid, flush=True)\ntime.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", parent], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        worker = int(proc.stdout.readline())
        assert not _gone(worker)
        proc.kill()
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while not _gone(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(worker)
    finally:
        proc.kill()


def test_command_line_passes_prune_and_overwrite(spec_file, tmp_path, monkeypatch):
    """Oracle: the keyword arguments build_dataset receives from the command line."""
    import simlab.dataset as dataset_mod

    seen = {}

    def fake(spec, root, **kw):
        seen.update(kw)
        raise SystemExit(0)

    monkeypatch.setattr(dataset_mod, "build_dataset", fake)
    for argv, want in ((["--prune"], (True, False)), (["--overwrite"], (False, True)), ([], (False, False))):
        seen.clear()
        with pytest.raises(SystemExit):
            main(["dataset", str(spec_file), "--out", str(tmp_path / "d"), *argv])
        assert (seen["prune"], seen["overwrite"]) == want


def test_a_spec_may_set_fluid_bubbles_and_mucus_for_every_preset(tmp_path):
    """Oracle: the override table as written, and the jobs' configs (every preset gets the three sections' values)."""
    spec = tmp_path / "wet.toml"
    spec.write_text(_replace_line("override", 'override = {render = {denoise = "off"}, fluid = {fill_mm = 4.0}, '
                                              'bubbles = {count = 5}, mucus = {film_variation = 0.5}}'))
    loaded = load_spec(spec)
    assert dict(loaded.override)["fluid"] == (("fill_mm", 4.0),)
    jobs = plan_jobs(loaded, tmp_path / "out")
    assert {(j.cfg.fluid.fill_mm, j.cfg.bubbles.count, j.cfg.mucus.film_variation) for j in jobs} == {(4.0, 5, 0.5)}


@pytest.mark.parametrize("line, message", [
    ("frames = 100000000000", r"frames: a sequence of 100000000000 frames at 64x48 needs at least [\d.]+ GiB of memory"),
    ("resolution = [100000, 100000]", r"resolution: a sequence of 4 frames at 100000x100000 needs at least [\d.]+ GiB of memory"),
    ("frames = 2000000", r"frames: 4 sequences of 2000000 frames at 64x48 need at least [\d.]+ GiB of disk"),
])
def test_sizes_this_machine_cannot_hold_are_refused_before_anything_is_written(tmp_path, capsys, monkeypatch, line, message):
    """Reproduction: the workers failed allocating 745 (149) GiB and ROOT was left holding manifest.jsonl,
    folds.json and dataset.json. Oracle: the estimate's own formula against a machine of 64 GiB memory and
    1 GiB of free disk (monkeypatched, so the test does not depend on this machine)."""
    import simlab.validation as validation

    monkeypatch.setattr(validation, "machine_memory", lambda: 64 * 2**30)
    monkeypatch.setattr(validation, "free_disk", lambda path: 2**30)
    key = line.split(" =")[0]
    spec = tmp_path / "tiny.toml"
    spec.write_text(_replace_line(key, line))
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["dataset", str(spec), "--out", str(out), "--workers", "1", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "\n" not in err and re.search(message, err), err
    assert not out.exists()
    w, h, n = (64, 48, int(line.split("= ")[1])) if key == "frames" else (100000, 100000, 4)
    memory, disk = validation.render_estimate(w, h, n)
    assert f"{(memory if 'memory' in message else 4 * disk) / 2**30:.1f} GiB" in err


def test_render_refuses_a_resolution_this_machine_cannot_hold(tmp_path, capsys, monkeypatch):
    import simlab.validation as validation

    monkeypatch.setattr(validation, "machine_memory", lambda: 64 * 2**30)
    with pytest.raises(SystemExit) as e:
        main(["render", str(ROOT / "scenes" / "barrel.toml"), "--out", str(tmp_path / "r"), "--resolution", "100000", "100000",
              "--frames", "1", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "\n" not in err and "resolution: a sequence of 1 frames at 100000x100000 needs at least" in err
    assert not (tmp_path / "r").exists()


def test_a_workers_progress_bars_create_no_named_semaphore():
    """Reproduction: after a killed worker, the command ended with "resource_tracker: There appear to be 1 leaked
    semaphore objects": tqdm's default multiprocessing lock, created in the worker. Oracle: in a fresh interpreter
    set up as a worker, a bar starts no resource tracker (nothing registered that a kill could leak); without the
    set-up it does (the check can fail)."""
    code = ("import sys, multiprocessing, multiprocessing.resource_tracker as rt\n"
            "multiprocessing.set_start_method('spawn')\n"  # as in a pool worker
            "from simlab.dataset.runners import _no_process_locks\n"
            "if sys.argv[1] == 'worker':\n    _no_process_locks()\n"
            "from tqdm import tqdm\n"
            "with tqdm(total=2, disable=False, file=open('/dev/null', 'w')) as bar:\n    bar.update(1)\n"
            "print(rt._resource_tracker._fd is not None)")
    runs = {k: subprocess.run([sys.executable, "-c", code, k], capture_output=True, text=True, cwd=ROOT, timeout=120)
            for k in ("worker", "plain")}
    assert all(r.returncode == 0 for r in runs.values()), {k: r.stderr for k, r in runs.items()}
    assert runs["worker"].stdout.strip() == "False" and runs["plain"].stdout.strip() == "True"


@pytest.mark.slow
def test_a_killed_worker_leaves_no_leaked_semaphore_warning(tmp_path):
    spec = tmp_path / "two.toml"
    spec.write_text('presets = ["barrel"]\nseeds = {first = 100, count = 2, test = 1}\nframes = 6\nresolution = [32, 24]\n'
                    'spp = 1\noverride = {render = {denoise = "off"}}\n')
    root = tmp_path / "d"
    cmd = [sys.executable, "-m", "simlab.cli", "dataset", str(spec), "--out", str(root), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    done, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_when_rendering, args=(root / "barrel_s100", 1, done, killed), daemon=True)
    killer.start()
    try:
        _, err = proc.communicate(timeout=300)
    finally:
        done.set()
        killer.join()
    assert proc.returncode == 0 and len(killed) == 1, err
    assert "leaked semaphore" not in err and "resource_tracker" not in err, err


def test_a_group_sigterm_while_a_worker_starts_does_not_kill_it(tmp_path):
    """Reproduction of a rare failure of the SIGTERM-to-the-group test under load: a worker still importing (not yet
    in its own process group, SIGTERM not yet ignored) was killed by the group's SIGTERM and its job came back as a
    crash. Oracle: the worker, signalled at once after its start, still ends normally (exit status 0) when told to."""
    code = ("import os, signal, sys\n"
            "from simlab.dataset.runners import _PoolRunner\n"
            "signal.signal(signal.SIGTERM, lambda *a: None)\n"  # this process survives it (a handler is not inherited by exec)
            "runner = _PoolRunner(1)\n"
            "slot = runner._start(0)\n"
            "os.killpg(0, signal.SIGTERM)\n"  # at once: the worker's interpreter is still starting
            "slot['conn'].send(None)\n"
            "slot['proc'].join(120)\n"
            "print(slot['proc'].exitcode)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=180,
                         start_new_session=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "0", (out.stdout, out.stderr)
