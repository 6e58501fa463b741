"""The seed registry: every random stream of simlab and colonorm, named once, drawn from one seed.

A run has one integer seed (a scene's ``seed``, a training's ``seed``, a calibration's ``seed``). Each part
that draws random numbers names its component in :data:`COMPONENTS` and gets its own stream:

    stream(seed, "colon.centreline")          # a numpy Generator
    seed_int(seed, "frame", i)                # an int (Mitsuba's sampler, torch.manual_seed)

both built on ``np.random.SeedSequence(seed, spawn_key=(COMPONENTS[component], *index))``: the component id
and the indices (frame, sub-frame, epoch, item, ...) are the spawn key, so two components, or two indices of
one component, never share a stream, and adding a component moves none of the others. The ids are fixed:
a new component takes a new id, an id is never reused or renumbered.

Seed schemes. :data:`SEED_SCHEME` (2) is this registry. Scheme 1 (:data:`LEGACY_SEED_SCHEME`) is the set of
formulas used before it, kept byte for byte at each drawing site so that sequences and trainings made with
it can be resumed and repeated exactly: ``SeedSequence(seed).spawn(6)`` for the colon and ``.spawn(2)`` for
the trajectory (so the trajectory's two streams were the colon's centreline and radius streams),
``default_rng([seed, 0x7E55E1])`` / ``[seed, 0x3C0C05]`` / ``[seed, 0xB0B1E5]`` for the vessel texture, the
mucus film and the bubbles, ``seed * 100003 + i`` for frame ``i``'s render and sensor noise, ``frame * k + j``
for its sub-frames, ``seed + it * n + k`` for calibration renders, ``seed * 1_000_003 + epoch`` for a
train-nd epoch's order (``seed * 7919 + phase`` in place of the seed for train-nr), ``SeedSequence([seed,
epoch, index])`` for an item's augmentation. The scheme a sequence was rendered with is its config's
``seed_scheme`` (meta.json), the scheme of a training its config.json's ``seed_scheme``; a config without
the field is scheme 1 (:func:`scheme_of`), and scheme 1 is left out of the scene config's dict form so that
the hashes and comparisons of scheme-1 configs are those they always were.

Numpy and the standard library only: simlab and colonorm both import it.
"""

from __future__ import annotations

from types import MappingProxyType

import numpy as np

SEED_SCHEME = 2
"""The seed scheme of new renders and trainings: this registry."""
LEGACY_SEED_SCHEME = 1
"""The formulas used before the registry (see the module docstring); what a config without ``seed_scheme`` means."""
SEED_SCHEMES = (LEGACY_SEED_SCHEME, SEED_SCHEME)

COMPONENTS = MappingProxyType({
    # simlab: the colon (simlab.colon.build_colon), one stream per independent part
    "colon.centreline": 1,
    "colon.radius": 2,
    "colon.taeniae": 3,
    "colon.folds": 4,
    "colon.sessile_polyps": 5,
    "colon.pedunculated_polyps": 6,
    # simlab: the camera path (simlab.trajectory.make_trajectory)
    "trajectory.barrel": 7,
    "trajectory.enface": 8,
    # simlab: scene shapes and objects (simlab.scene, simlab.objects)
    "scene.vessel_texture": 9,
    "scene.mucus_film": 10,
    "objects.bubbles": 11,
    # simlab: rendering (simlab.sequence, simlab.sensor, simlab.calibrate); index (frame[, sub-frame])
    "frame": 12,
    "subframe": 13,
    "sensor.noise": 14,
    "calibration": 15,
    # colonorm: training (colonorm.run, colonorm.train, colonorm.train_nr)
    "train.epoch_order": 16,
    "train.sample_draw": 17,
    "nr.phase_order": 18,
})
"""Component name -> its fixed id (the first entry of the spawn key)."""


def check_scheme(scheme, where: str = "seed_scheme") -> int:
    """``scheme`` when it is one of :data:`SEED_SCHEMES`, else a one-line ``ValueError`` naming ``where``."""
    if isinstance(scheme, bool) or not isinstance(scheme, (int, np.integer)) or int(scheme) not in SEED_SCHEMES:
        raise ValueError(f"{where}: expected one of {', '.join(map(str, SEED_SCHEMES))}, got {scheme!r}")
    return int(scheme)


def scheme_of(record: dict) -> int:
    """The seed scheme of a recorded config (a meta.json ``config``, a config.json): its ``seed_scheme``,
    :data:`LEGACY_SEED_SCHEME` when it has none (it was written before the registry)."""
    return check_scheme(record.get("seed_scheme", LEGACY_SEED_SCHEME))


def seed_sequence(seed: int, component: str, *index: int) -> np.random.SeedSequence:
    """``SeedSequence(seed, spawn_key=(COMPONENTS[component], *index))``: the root of one stream."""
    if component not in COMPONENTS:
        raise KeyError(f"seed component {component!r} is not registered (known: {', '.join(COMPONENTS)})")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    if any(isinstance(i, bool) or not isinstance(i, (int, np.integer)) or i < 0 for i in index):
        raise ValueError(f"seed index: expected integers >= 0, got {index!r}")
    return np.random.SeedSequence(int(seed), spawn_key=(COMPONENTS[component], *(int(i) for i in index)))


def stream(seed: int, component: str, *index: int) -> np.random.Generator:
    """The numpy Generator of ``component`` (at ``index``) of ``seed``."""
    return np.random.default_rng(seed_sequence(seed, component, *index))


def seed_int(seed: int, component: str, *index: int, bits: int = 32) -> int:
    """An integer seed in ``[0, 2**bits)`` (``bits`` 32 or 64) of ``component`` (at ``index``) of ``seed``,
    for what takes an int: Mitsuba's sampler (32 bits), ``torch.Generator().manual_seed``, a numpy seed."""
    if bits not in (32, 64):
        raise ValueError(f"bits: expected 32 or 64, got {bits!r}")
    dtype = np.uint32 if bits == 32 else np.uint64
    return int(seed_sequence(seed, component, *index).generate_state(1, dtype)[0])
