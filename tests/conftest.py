"""Fixtures shared across test modules."""

import json
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for the module: on the shared 2-core machine oversubscribed threads are many times slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _listing(folder: Path) -> dict:
    """Every file under ``folder`` with its size and modification time."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def tiny_sequence(tmp_path_factory):
    """``tiny_sequence(cfg) -> Path``: the folder ``simlab.sequence.render_sequence`` writes for the scene config
    ``cfg``, rendered once per session for each distinct config (compared as its whole resolved dict).

    The folders are read only: every later request, and the end of the session, checks that no file in them
    was added, removed or rewritten. A test that writes into its sequence renders (or copies) its own.
    simlab is imported on the first call, not when the tests are collected.
    """
    folders: dict[str, tuple[Path, dict]] = {}

    def unchanged(key: str) -> Path:
        out, files = folders[key]
        now = _listing(out)
        assert now == files, (f"the shared sequence {out} was changed by a test (files added, removed or rewritten: "
                              f"{sorted(set(now.items()) ^ set(files.items()))[:5]}); a test that writes into its "
                              "sequence needs its own copy")
        return out

    def render(cfg) -> Path:
        from simlab.config import to_dict
        from simlab.sequence import render_sequence

        key = json.dumps(to_dict(cfg), sort_keys=True)
        if key not in folders:
            out = tmp_path_factory.mktemp("sequence") / cfg.name
            render_sequence(cfg, out, progress=False)
            folders[key] = out, _listing(out)
        return unchanged(key)

    yield render
    for key in folders:
        unchanged(key)
