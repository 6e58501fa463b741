"""`simlab dataset`: a pool, Ray and this process write the same bytes; a killed worker is retried;
a rerun keeps complete sequences; bad specs get one line; folds.json is colonorm's format.

Byte comparisons cover every file of the data set except the lock files (they name the process
holding them). Three kinds of file legitimately hold timings and are compared with those removed:
``meta.json`` without ``timing_s`` (and ``git_revision``: the checkout's commit, which moves when a
commit lands between two runs), ``dataset.json`` without its ``run`` keys, and each ``manifest.jsonl``
with the size and SHA-256 of those two files masked (nothing else).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from simlab import c3vd
from simlab.cli import _bare_ray_flag, main
from simlab.dataset import (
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


def assert_same_dataset(a: Path, b: Path, final_state_manifests: frozenset = frozenset()) -> None:
    """Every file of ``a`` and ``b`` is the same (timings removed, see the module docstring); manifests of the
    sequences in ``final_state_manifests`` are compared by the state they record (a retried run appends more)."""
    fa, fb = _files(a), _files(b)
    assert fa == fb
    differ = [f for f in fa if _comparable(a, f, f.split("/")[0] in final_state_manifests)
              != _comparable(b, f, f.split("/")[0] in final_state_manifests)]
    assert not differ, differ
    frames = [f for f in fa if f.endswith("_color.png")]
    assert len(frames) == 16  # the comparison saw every frame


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
    assert verify_dataset(root) == []
    # the root manifest lists each sequence as a sub-folder of simlab render's, and the files it wrote itself
    records = [json.loads(line) for line in (root / "manifest.jsonl").read_text().splitlines()]
    assert records[0]["tool"] == "simlab dataset"
    assert [r["path"] for r in records if r.get("folder") == "simlab render"] == NAMES
    assert json.loads((root / NAMES[0] / "manifest.jsonl").read_text().splitlines()[0])["tool"] == "simlab render"


def test_contact_sheet_holds_the_frames(serial):
    import cv2

    root, _ = serial
    img = cv2.imread(str(root / "contact_sheets" / "barrel_s100.png"), cv2.IMREAD_COLOR)[..., ::-1]
    assert img.shape == (4 * 48, 4 * 64, 3)  # 4 frames (rows) x RGB | depth | normals | specular
    for row, i in enumerate((0, 1, 2, 3)):
        frame = c3vd.read_frame(root / "barrel_s100", i)
        tile = img[row * 48:(row + 1) * 48, :64]
        assert (tile[24:] == frame["rgb"][24:]).all()  # below the label, the RGB tile is the frame itself
        spec = img[row * 48:(row + 1) * 48, 192:256, 0]
        assert ((spec[24:] > 0) == frame["specular"][24:]).all()
    assert (root / "contact_sheets" / "barrel_s100.png").read_bytes() == contact_sheet(root / "barrel_s100")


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
    assert frames == {f"enface_s101/0002_{k}" for k in c3vd.FRAME_FILES} - {"enface_s101/0002_depth.tiff"}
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
        (_replace_line("presets", 'presets = ["barel"]'), "tiny.toml: presets[0]: unknown preset 'barel' (known: barrel, c3vd_like, enface, transition"),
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


@pytest.mark.slow
def test_sigterm_stops_the_workers_at_a_frame_boundary_and_a_rerun_finishes(serial, spec_file, tmp_path):
    root = tmp_path / "stopped"
    cmd = [sys.executable, "-m", "simlab.cli", "dataset", str(spec_file), "--out", str(root), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:  # stop once the first frames are written
        if any('"0000_color.png"' in p.read_text() for p in root.glob("*/manifest.jsonl")):
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "simlab: interrupted: " in err and "run the same command again" in err
    doc = _dataset_json(root)
    assert not doc["complete"] and "interrupted" in doc["counts"]["by_status"]
    result = build_dataset(load_spec(spec_file), root, workers=2, progress=False)
    assert result.kept + result.rendered == 4
    assert verify_dataset(root) == []
    assert_same_dataset(serial[0], root, final_state_manifests=frozenset(NAMES + ["manifest.jsonl"]))
