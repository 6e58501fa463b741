"""Fixtures of colonorm's tests that more than one module reads (read only: a test that writes into one makes its own)."""

import pytest


@pytest.fixture(scope="session")
def plane(tmp_path_factory):
    """The textured-plane sequence of :func:`tests.colonorm.test_train.write_plane_sequence` (6 frames, 64x64)."""
    from tests.colonorm.test_train import write_plane_sequence

    return write_plane_sequence(tmp_path_factory.mktemp("data") / "plane")


@pytest.fixture(scope="session")
def full_run(plane, tmp_path_factory):
    """Five uninterrupted steps (two epochs and a half of 2 batches), with augmentation.

    Trained on one torch thread, as the modules that read it run (``one_torch_thread``):
    test_train.py resumes a killed copy of this run there and compares the two bit for bit."""
    import torch

    from colonorm.train import train_nd
    from tests.colonorm.test_train import config

    out = tmp_path_factory.mktemp("full")
    cfg = config(plane, out, augment=True, val_data=(plane,), val_every=5)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = train_nd(cfg)
    finally:
        torch.set_num_threads(threads)
    return cfg, res
