"""What the PyTorch mirrors share: their command line and the timed loop that prints
`{"ms_per_step": ...}` for `cip bench` to read."""

import argparse
import json
import time

import torch


def parser(doc: str) -> argparse.ArgumentParser:
    """A B x T batch, the timed steps, the thread count, the action size and the device."""
    p = argparse.ArgumentParser(description=doc)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--length", type=int, required=True)
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--action-dim", type=int, default=6)
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    return p


def report(step, steps: int, device: torch.device) -> None:
    """One untimed `step()`, then the mean of `steps` timed ones, printed as one JSON line."""
    step()
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    sync()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    sync()
    ms = (time.perf_counter() - start) / steps * 1e3
    print(json.dumps({"ms_per_step": ms, "threads": torch.get_num_threads(), "torch": torch.__version__}))
