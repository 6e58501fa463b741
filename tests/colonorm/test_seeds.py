"""The seed registry (colonorm.layout.seeds) and colonorm's training streams at both seed schemes.

Oracles: numpy's own ``SeedSequence(seed, spawn_key=...)`` for the registry's streams; reference values computed
from the formulas before the registry (scheme 1) and hard-coded here; pairwise comparison of first draws.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from colonorm.layout.seeds import COMPONENTS, LEGACY_SEED_SCHEME, SEED_SCHEME, check_scheme, scheme_of, seed_int, stream


def test_the_registry_is_one_table_of_distinct_ids():
    assert len(set(COMPONENTS.values())) == len(COMPONENTS)
    assert all(isinstance(v, int) and v >= 1 for v in COMPONENTS.values())
    assert SEED_SCHEME == 2 and LEGACY_SEED_SCHEME == 1


@pytest.mark.parametrize("seed", [0, 1, 7, 123456])
def test_every_component_draws_its_own_stream(seed):
    """Oracle: the first draws of every pair of components (and of two indices of one) differ."""
    first = {name: stream(seed, name).random(3).tolist() for name in COMPONENTS}
    for a, b in itertools.combinations(first, 2):
        assert first[a] != first[b], (a, b)
    ints = {name: seed_int(seed, name) for name in COMPONENTS}
    assert len(set(ints.values())) == len(ints)
    assert stream(seed, "frame", 0).random() != stream(seed, "frame", 1).random()
    assert seed_int(seed, "subframe", 3, 0) != seed_int(seed, "subframe", 0, 3)


def test_a_stream_is_numpys_seed_sequence_with_the_component_as_spawn_key():
    ss = np.random.SeedSequence(5, spawn_key=(COMPONENTS["frame"], 4))
    assert stream(5, "frame", 4).random() == np.random.default_rng(ss).random()
    assert seed_int(5, "frame", 4) == int(ss.generate_state(1, np.uint32)[0])
    assert seed_int(5, "frame", 4, bits=64) == int(ss.generate_state(1, np.uint64)[0])
    assert 0 <= seed_int(2**40, "calibration", 1, 2) < 2**32


def test_bad_components_seeds_and_schemes_are_refused():
    with pytest.raises(KeyError, match="not registered"):
        stream(0, "colon.texture")
    with pytest.raises(ValueError, match="seed: expected an integer >= 0"):
        stream(-1, "frame")
    with pytest.raises(ValueError, match="seed index"):
        seed_int(0, "frame", -2)
    with pytest.raises(ValueError, match="seed_scheme: expected one of 1, 2, got 3"):
        check_scheme(3)


def test_a_record_without_the_field_is_scheme_1():
    assert scheme_of({}) == 1 and scheme_of({"seed": 4}) == 1
    assert scheme_of({"seed_scheme": 2}) == 2


def test_the_training_streams_at_scheme_1_are_the_formulas_before_the_registry():
    """Oracle: values of item_seed, epoch_order and NR's phase order computed before the registry existed."""
    from colonorm.run import epoch_order, item_seed
    from colonorm.train_nr import phase_order

    assert item_seed(7, 2, 5, 1) == 3212762053
    assert epoch_order(10, 7, 2, 1).tolist() == [4, 7, 5, 8, 6, 1, 3, 2, 9, 0]
    assert phase_order(10, 7, 2, 3, 1).tolist() == epoch_order(10, 7 * 7919 + 2, 3, 1).tolist()
    assert item_seed(7, 2, 5) == seed_int(7, "train.sample_draw", 2, 5)  # scheme 2 is the default
    assert epoch_order(50, 7, 2).tolist() != epoch_order(50, 7, 2, 1).tolist()
    assert phase_order(50, 7, 1, 0).tolist() != phase_order(50, 7, 2, 0).tolist()
    assert sorted(phase_order(50, 7, 1, 0).tolist()) == list(range(50))


def test_an_old_training_config_reads_as_scheme_1_and_a_new_one_as_scheme_2():
    from colonorm.config_io import config_from_dict
    from colonorm.configs import TrainConfig, TrainNRConfig, config_to_dict
    from colonorm.run import resumed_seed_scheme
    from colonorm.train_nr import _upgrade_run_config

    assert TrainConfig().seed_scheme == 2 and TrainNRConfig().seed_scheme == 2
    new = config_to_dict(TrainConfig())
    assert new["seed_scheme"] == 2 and config_from_dict(new).seed_scheme == 2
    old = {k: v for k, v in new.items() if k != "seed_scheme"}
    assert config_from_dict(old).seed_scheme == 1
    assert resumed_seed_scheme(_upgrade_run_config(config_to_dict(TrainNRConfig()) | {"seed_scheme": 2})) == 2
    nr_old = {k: v for k, v in config_to_dict(TrainNRConfig()).items() if k != "seed_scheme"}
    assert resumed_seed_scheme(_upgrade_run_config(nr_old)) == 1
