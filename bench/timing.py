"""What the PyTorch mirrors share: their command line, the timed loop that prints
`{"ms_per_step": ...}` for `cip bench` to read, and the phase clock behind `--phases`."""

import argparse
import json
import time
from contextlib import contextmanager

import torch

# Seconds by phase path ("actor step/backward"), while `report` records phases; else None.
_phases: dict[str, float] | None = None
_open: list[str] = []


@contextmanager
def phase(name: str):
    """Time the block as `name` inside the phases open now (as `cip`'s `profile::span`)."""
    if _phases is None:
        yield
        return
    _open.append(name)
    path = "/".join(_open)
    _phases.setdefault(path, 0.0)
    start = time.perf_counter()
    try:
        yield
    finally:
        _phases[path] += time.perf_counter() - start
        _open.pop()


def parser(doc: str) -> argparse.ArgumentParser:
    """A B x T batch, the timed steps, the thread count, the action size and the device."""
    p = argparse.ArgumentParser(description=doc)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--length", type=int, required=True)
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--action-dim", type=int, default=6)
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--phases", action="store_true", help="also print ms per update by phase (CPU)")
    return p


def report(step, steps: int, device: torch.device, phases: bool = False) -> None:
    """One untimed `step()`, then the mean of `steps` timed ones, printed as one JSON line;
    with `phases`, also each phase's ms per step."""
    global _phases
    step()
    if phases:
        _phases = {}
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    sync()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    sync()
    ms = (time.perf_counter() - start) / steps * 1e3
    out = {"ms_per_step": ms, "threads": torch.get_num_threads(), "torch": torch.__version__}
    if _phases is not None:
        out["phases"] = {path: s / steps * 1e3 for path, s in _phases.items()}
    print(json.dumps(out))
