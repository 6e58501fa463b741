"""``python -m simlab.demo`` ends, like every command, with one line naming what it wrote and where.

Oracle: the folder's listing after the run (the sequences and strips it names are there)."""

from __future__ import annotations

import shutil

from simlab.config import SCENES
from simlab.demo import main


def test_the_demo_ends_naming_its_folder(tmp_path, capsys):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    shutil.copy(SCENES / "barrel.toml", scenes / "barrel.toml")
    out = tmp_path / "demo"
    main(out=out, frames=2, width=32, spp=1, scenes=scenes)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == f"wrote the sequence and strip (<preset>_strip.png) of 1 preset to {out}/"
    assert (out / "barrel" / "meta.json").is_file() and (out / "barrel_strip.png").is_file()
