"""A screenshot of ``colonorm evaluate``'s report.html, the page the README shows.

Renders three short held-out-style sequences (barrel, en face, transition; 8 frames at 160x128), makes two
"methods" from their ground-truth depth with 5 % and 15 % log-normal noise (a stand-in for two networks, so
the page has numbers to compare without hours of training), evaluates them with ``colonorm evaluate`` and
photographs the page in Debian's headless chromium. Seeds: the sequences are rendered at
``simset.COMMITTED_SEED_SCHEME``, the committed picture's seed scheme.

    python benchmarks/evaluation_page.py --out benchmarks/results [--work out/evaluation_page]
"""

from __future__ import annotations

import simlab  # noqa: F401  (first: it points drjit at a usable libLLVM)

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import tifffile
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simset import committed  # noqa: E402

from colonorm.data import encode_depth, open_sequence  # noqa: E402
from colonorm.evaluate import evaluate  # noqa: E402
from simlab.config import apply_overrides, load_preset, override  # noqa: E402
from simlab.sequence import render_sequence  # noqa: E402


def make_data(work: Path) -> tuple[Path, tuple[Path, Path]]:
    """The three sequences, their folds file and the two noisy predictions (all resumable)."""
    data, names = work / "data", []
    for preset in ("barrel", "enface", "transition"):
        base = load_preset(preset)
        if preset == "transition":
            base = override(base, "trajectory", transition_frames=2, n_frames=8)
        scene = committed(apply_overrides(base, frames=8, resolution=(160, 128), spp=4, seed=104))
        render_sequence(scene, data / f"{preset}_s104", progress=False)
        names.append(f"{preset}_s104")
    folds = {"format": "colonorm-folds", "seed": 0, "test_per_fold": 3, "sequences": names,
             "folds": [{"fold": 0, "train": [], "test": names}]}
    (data / "folds.json").write_text(json.dumps(folds))
    rng = np.random.default_rng(0)
    preds = []
    for name, noise in (("ground truth, 5 % noise", 0.05), ("ground truth, 15 % noise", 0.15)):
        root = work / name.replace(" ", "_").replace(",", "").replace("%", "pc")
        for q in names:
            seq, out = open_sequence(data / q), root / q
            out.mkdir(parents=True, exist_ok=True)
            for i in range(len(seq)):
                d = seq.read_frame(i).depth_mm
                tifffile.imwrite(out / f"{i:04d}_depth.tiff", encode_depth((d * np.exp(noise * rng.standard_normal(d.shape))).astype(np.float32)))
        preds.append(root)
    return data, tuple(preds)


def main(out: Path = Path("benchmarks/results"), work: Path = Path("out/evaluation_page")) -> None:
    """Evaluate the two stand-in methods and write OUT/evaluation_page.png (a screenshot of WORK/eval/report.html)."""
    data, preds = make_data(work)
    shutil.rmtree(work / "eval", ignore_errors=True)  # the work folder is this script's own
    evaluate(data, data / "folds.json", preds, work / "eval", names=("5 % noise", "15 % noise"), progress=False, figure_frames=1)
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("chromium is needed for the screenshot (apt-get install chromium)")
    out.mkdir(parents=True, exist_ok=True)
    subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                    "--allow-file-access-from-files", "--window-size=1100,1500", "--virtual-time-budget=4000",
                    f"--user-data-dir={work / 'chromium-profile'}", f"--screenshot={out / 'evaluation_page.png'}",
                    (work / "eval" / "report.html").resolve().as_uri()], check=True, capture_output=True, timeout=300)
    print(f"wrote {out / 'evaluation_page.png'} (the page: {work / 'eval' / 'report.html'})")


if __name__ == "__main__":
    tyro.cli(main)
