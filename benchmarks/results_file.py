"""The machine description and the JSON file every benchmark writes its rows with."""

from __future__ import annotations

import json
import os
import platform
import time

import jax

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def machine() -> dict:
    """Where and with what the numbers were measured."""
    return dict(machine=platform.processor() or platform.machine(), cpus=os.cpu_count(), jax=jax.__version__,
                python=platform.python_version(), backend=jax.default_backend(),
                devices=[str(d) for d in jax.devices()], date=time.strftime("%Y-%m-%d %H:%M"))


def write(name: str, payload: dict) -> str:
    """``payload`` with :func:`machine` to ``benchmarks/results/<name>_<backend>.json``."""
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, f"{name}_{jax.default_backend()}.json")
    with open(path, "w") as fh:
        json.dump(dict(payload, **machine()), fh, indent=2)
    return path
