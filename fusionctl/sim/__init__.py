"""The simulator: synthetic experiment campaigns in the real vendor formats, with truth beside them.

``simulate_campaign(spec, out_dir, *, seed=None, only=None, overwrite=False, jobs=1)`` writes one
run folder per run (raw/rtde.csv, raw/MT_<id>-000.txt, raw/optical.csv, raw/tracker.csv,
truth.parquet, run.toml) plus campaign.json and pipeline.toml; ``load_simulate_spec`` /
``parse_simulate`` turn a pipeline's ``[simulate]`` table into a typed ``SimulateSpec``.
docs/simulator.md describes the physics and every parameter's source.

The names are imported on first use (PEP 562): reading a pipeline's ``[simulate]`` table
(``fusionctl.sim.spec``) then costs no import of the simulator's numerics (scipy.signal,
Pinocchio, numba: about 2 CPU-s in a fresh process).
"""

from __future__ import annotations

import importlib

_FROM = {"run_seed": "campaign", "select_runs": "campaign", "simulate_campaign": "campaign",
         "simulate_run": "campaign",
         **{name: "spec" for name in ("SECTIONS", "RunGroup", "RunSpec", "SimulateSpec", "load_simulate_spec",
                                      "parse_simulate", "run_name", "single_path_spec")}}

__all__ = ["SECTIONS", "RunGroup", "RunSpec", "SimulateSpec", "load_simulate_spec", "parse_simulate", "run_name",
           "run_seed", "select_runs", "simulate_campaign", "simulate_run", "single_path_spec"]


def __getattr__(name: str):
    if name in _FROM:
        value = getattr(importlib.import_module(f"fusionctl.sim.{_FROM[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'fusionctl.sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FROM))
