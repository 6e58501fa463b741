"""Progress: one bar over every frame, with the sequences in its postfix."""

from __future__ import annotations

import re
import threading
from pathlib import Path

from colonorm.files import MANIFEST
from simlab.dataset.jobs import SequenceJob


class _Progress:
    """One tqdm bar over every frame of the data set. Frames of a running sequence are counted as its
    manifest records them (``NNNN_color.png``), polled from a thread; the rest when the sequence ends."""

    _COLOR = re.compile(rb'"path": "(\d+)_color\.png"')

    def __init__(self, total_frames: int, done_frames: int, n_sequences: int, done_sequences: int, enabled: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=total_frames, initial=done_frames, unit="frame", desc="simlab dataset", disable=not enabled,
                        dynamic_ncols=True, smoothing=0.05)
        self.n, self.done = n_sequences, done_sequences
        self.lock = threading.Lock()
        self.state: dict[str, dict] = {}  # per sequence: its manifest, how far it was read, the frames counted
        self.running: set[str] = set()
        self.halt = threading.Event()
        self._postfix()
        self.thread = threading.Thread(target=self._poll_loop, name="simlab-dataset-progress", daemon=True)
        if enabled:
            self.thread.start()

    def _postfix(self) -> None:
        self.bar.set_postfix_str(f"{self.done}/{self.n} sequences", refresh=False)

    def watch(self, job: SequenceJob) -> None:
        """Count ``job``'s frames as they are written (again after a retry: frames counted before stay counted)."""
        with self.lock:
            self.state.setdefault(job.name, {"path": Path(job.path) / MANIFEST, "offset": 0, "seen": set(), "n": job.n_frames})
            self.running.add(job.name)

    def finish(self, job: SequenceJob, complete: bool) -> None:
        """``job`` came back: when complete, the frames not counted yet (kept ones included) count now."""
        with self.lock:
            self.running.discard(job.name)
            if complete:
                w = self.state.pop(job.name, None)
                self.bar.update(job.n_frames - (len(w["seen"]) if w else 0))
                self.done += 1
            self._postfix()
            self.bar.refresh()

    def add(self, frames: int) -> None:
        with self.lock:
            self.bar.total += frames
            self.bar.refresh()

    def _poll_loop(self) -> None:
        while not self.halt.wait(0.5):
            with self.lock:
                for name in self.running:
                    w = self.state[name]
                    try:
                        with open(w["path"], "rb") as f:
                            f.seek(w["offset"])
                            data = f.read()
                    except OSError:
                        continue
                    end = data.rfind(b"\n") + 1
                    w["offset"] += end
                    new = {i for i in map(int, self._COLOR.findall(data[:end])) if i < w["n"]} - w["seen"]
                    if new:
                        w["seen"] |= new
                        self.bar.update(len(new))

    def close(self) -> None:
        self.halt.set()
        if self.thread.is_alive():
            self.thread.join(timeout=2)
        self.bar.close()
