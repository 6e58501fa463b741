"""``simlab dataset SPEC.toml --out ROOT``: many sequences, their folds and pictures, from one spec.

A **spec** (TOML) names the presets, the seeds (and which are held out for testing), the size of
every sequence, and optional sweeps; each combination is one sequence::

    name = "small"                                  # optional (default: the spec file's name)
    presets = ["barrel", "enface"]                  # scenes/<name>.toml, or paths (relative to the spec)
    seeds = {first = 100, count = 4, test = 1}      # per preset: 100..103, the last 1 held out
    # seeds = {train = [100, 101, "105-109"], test = [200, "300-301"]}   (lists; "A-B" = A..B)
    frames = 24                                     # optional: trajectory.n_frames of every preset
    resolution = [160, 128]                         # optional: camera width and height
    spp = 8                                         # optional: render.spp
    [override]                                      # optional: any preset field, for every preset
    render = {denoise = "off"}
    [sweep]                                         # optional: one sequence per combination
    mu = [1.0, 2.8]                                 # light.mu
    light_offset_mm = [[0, 0, 0], [3.5, 0, 0]]      # light.offset_mm (camera frame, mm)
    camera_model = ["pinhole", "omni"]              # camera.model
    # seed_scheme = 1                               # optional: the seed scheme (default: ROOT's, 2 for a new ROOT)

With ``frames``, a transition preset turns over a third of the frames (``simlab.config.short_transition``,
as ``benchmarks/simset.py``, the demo and ``simlab render --frames`` with too few frames for the preset's turn do). Sequences are named
``<preset>_s<seed>[_mu<mu>][_off<x>_<y>_<z>][_<camera model>]`` (a sweep's -0.0 is read as 0) and rendered into ``ROOT/<name>/`` by
:func:`simlab.sequence.render_sequence` (the C3VD layout of ``simlab render``).

**Seeds depend only on the spec.** A seed whose colon or trajectory cannot be planned (simlab refuses
it with a ``ValueError`` before writing anything) is replaced by ``seed + W``, then ``seed + 2 W``, ...
(at most :data:`MAX_REPLACEMENTS` times), where ``W`` is the width of the spec's seed span
(``max - min + 1`` over train and test seeds): replacements never meet another seed, and train and
test seeds stay disjoint (they differ modulo ``W``). Planning is deterministic, so every way of
running a spec (serially, with a pool, on Ray) renders the same seeds, byte for byte.

``ROOT`` gets, besides one folder per sequence:

* ``folds.json``: one fold in colonorm's folds format (:mod:`colonorm.data.folds`, written here
  without importing it: that package imports torch): test = every sequence of a test seed. It is
  written together with dataset.json (at the start of a run, as sequences are replaced, at the end),
  so the two always name the same sequences and splits; dataset.json's ``complete`` says whether all
  of them are rendered;
* ``dataset.json``: the resolved spec and its SHA-256 (``spec_sha256``), versions, and per sequence its
  preset, view type, seed, split, sweep values, replaced seeds, status, what rendered it
  (``rendered_by``: simlab, Mitsuba and drjit versions and the variant, from its meta.json) and the
  drjit thread count its bytes depend on (``drjit_threads``, see *Same bytes* below); what depends on
  the run (attempts, threads, frames rendered or kept, timings, the mode) is under the ``run`` keys only;
* ``contact_sheets/<name>.png``: a few frames of each sequence (RGB | depth with its colour bar in mm | normals with their key | occlusion | specular).

**Ownership, nested.** ``ROOT`` is an :class:`colonorm.files.OwnedFolder` of ``simlab dataset`` (its
lock is held for the whole run; its manifest lists dataset.json, folds.json, the contact sheets, and
each sequence folder as a sub-folder owned by ``simlab render``, recorded before it is rendered).
Each sequence folder is locked and recorded by ``simlab render``'s own machinery, in the worker
that renders it. A folder holding files neither command wrote is refused.

**Resume, and a spec edited between runs.** Before anything is written, every sequence folder in
ROOT is checked against the spec: a folder the spec no longer names (a preset, seed or sweep value
taken out) is refused, in one line, unless ``prune`` (``--prune``) removes it (only the files simlab
wrote, by their manifests; its contact sheet too); a folder of a sequence the spec names but whose
meta.json records another config, another Mitsuba variant or Mitsuba/drjit version, or whose bytes
depend on another drjit thread count, is refused unless ``overwrite`` (``--overwrite``) renders it
again (again removing only what simlab wrote). A spec that only adds sequences, or changes nothing a
sequence depends on (its name, comments), continues the data set. A sequence whose meta.json says
complete, with the spec's config, and whose every file matches its manifest (size, SHA-256) is not
dispatched again; any other sequence goes to :func:`render_sequence`, which keeps the frames that
verify and renders the rest. A worker that dies (killed, out of memory) has its sequence retried
(``retries`` times); the retry resumes per frame.

**Parallel.** ``workers = 1`` renders in this process; ``workers = N > 1`` starts N worker processes
(spawned once, each reused across sequences; every sequence builds its own Mitsuba scene), each in
its own process group (a Ctrl-C or a SIGTERM to the command's process group reaches only this
process, which asks every worker once, through an event, to stop after its current frame) and, on
Linux, killed with this process (``PR_SET_PDEATHSIG``); ``ray = ADDRESS`` submits the same jobs as Ray
tasks (``num_cpus`` = the job's threads, and one GPU each when simlab renders with a CUDA variant;
each task writes its sequence folder itself, so on a cluster ROOT must be on a file system that
every node mounts at the same path; stopping cancels each task once, which Ray delivers as a Ctrl-C:
the task stops after its frame). Each job carries this process's Mitsuba variant and Mitsuba and
drjit versions: a worker sets that variant, and one that cannot (another variant already set in it,
other versions installed) refuses the job in one line. Each sequence renders with a number of drjit
threads (also OpenCV's and OIDN's, :func:`set_threads`) that is part of its job: ``threads`` if given,
else the mode's (serial: the cores; pool: ``cores // N``; Ray: 1) when its ``spp`` is a power of two,
else 1 in every mode.

**Same bytes.** Frames are rendered with seeds that depend only on the sequence. With the LLVM
variant, drjit sums a pixel's samples in an order that can depend on how its threads split the
image when ``spp`` is not a power of two (measured: last-bit differences in a few float pixels at
160x128 and 5 spp, and at 320x256 and 3 spp, between 1 and 2 threads and even between two runs with 2
threads; none at 64x48, none at any size for 2, 4, 8, 16 spp). So every mode (serial, pool, Ray) and
every rerun writes the same bytes when each sequence's spp is a power of two (any thread count) or it
renders with one drjit thread (the default for other spp); with ``threads`` > 1 and such an spp the
floats may differ in the last bit, which the 8-bit RGB PNG mostly, not always, hides. dataset.json
records that count per sequence (``drjit_threads``: None when any count gives the same bytes). OIDN's
output does not depend on its thread count (measured: 1 and 2). The CUDA variant was not measured here.

The modules, one per job (this package re-exports their public names): :mod:`~simlab.dataset.spec` (the
spec, sequence names and configs), :mod:`~simlab.dataset.jobs` (the jobs of a spec, seed replacements, thread
counts, whether a folder holds its sequence), :mod:`~simlab.dataset.worker` (rendering one sequence),
:mod:`~simlab.dataset.runners` (this process, a worker pool, Ray), :mod:`~simlab.dataset.progress` (the bar),
:mod:`~simlab.dataset.records` (a run's settings and result, versions, folds, contact sheets),
:mod:`~simlab.dataset.build` (:func:`build_dataset`), :mod:`~simlab.dataset.reconcile` (what ROOT holds already;
prune and overwrite), :mod:`~simlab.dataset.rendering` (one run in its open folder, dataset.json) and
:mod:`~simlab.dataset.verify` (:func:`verify_dataset`).
"""

from simlab.dataset.spec import (
    CONTACT_FRAMES,
    FORMAT,
    FORMAT_VERSION,
    MAX_REPLACEMENTS,
    SECTIONS,
    SPEC_KEYS,
    SWEEP_KEYS,
    TOOL,
    DatasetError,
    DatasetSpec,
    PresetRef,
    SpecError,
    load_spec,
    parse_spec,
    sequence_config,
    with_root_scheme,
    sequence_name,
)
from simlab.dataset.jobs import (
    SequenceJob,
    config_json,
    plan_jobs,
    render_threads,
    replacement,
    sequence_problems,
    with_run,
)
from simlab.dataset.worker import renderer_here, run_job, set_threads, use_renderer
from simlab.dataset.runners import PR_SET_PDEATHSIG, die_with_parent
from simlab.dataset.records import DatasetResult, contact_sheet, cores, folds_dict, render_variant
from simlab.dataset.build import build_dataset
from simlab.dataset.verify import verify_dataset

__all__ = [
    "CONTACT_FRAMES",
    "DatasetError",
    "DatasetResult",
    "DatasetSpec",
    "FORMAT",
    "FORMAT_VERSION",
    "MAX_REPLACEMENTS",
    "PR_SET_PDEATHSIG",
    "PresetRef",
    "SECTIONS",
    "SPEC_KEYS",
    "SWEEP_KEYS",
    "SequenceJob",
    "SpecError",
    "TOOL",
    "build_dataset",
    "config_json",
    "contact_sheet",
    "cores",
    "die_with_parent",
    "folds_dict",
    "load_spec",
    "parse_spec",
    "plan_jobs",
    "render_threads",
    "render_variant",
    "renderer_here",
    "replacement",
    "run_job",
    "sequence_config",
    "with_root_scheme",
    "sequence_name",
    "sequence_problems",
    "set_threads",
    "use_renderer",
    "verify_dataset",
    "with_run",
]
