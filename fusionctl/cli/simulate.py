"""`fusionctl simulate`: synthetic campaigns in the vendors' raw formats, with truth beside them."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import click

from fusionctl.cli._common import jobs_option, json_option, resolve_jobs
from fusionctl.cli._progress import simulate_progress
from fusionctl.core.paths import PATH_NAMES


@click.command("simulate")
@click.argument("pipeline", required=False, type=click.Path(dir_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output folder of the campaign.")
@click.option("--path", "path", help=f"Simulate one path instead of a pipeline: {', '.join(PATH_NAMES)}.")
@click.option("--feed", type=float, help="Feed in mm/s (with --path).")
@click.option("--reps", type=int, default=None, help="Repetitions (with --path; default 1).")
@click.option("--robot", default=None, help="Robot model the lab uses (with --path; default ur5e).")
@click.option("--seed", type=int, default=None, help="Campaign seed (overrides [simulate] seed; default 0).")
@click.option("--only", default=None, metavar="GLOB", help="Simulate only the runs whose names match GLOB.")
@click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a [simulate] parameter, e.g. --set optical.noise_m_s=0.005 (repeatable).")
@click.option("--overwrite", is_flag=True, help="Replace an existing simulate output folder.")
@jobs_option
@json_option('{"out": folder, "runs": [run folders written]}.')
def command(pipeline, out, path, feed, reps, robot, seed, only, sets, overwrite, jobs, as_json) -> None:
    """Simulate PIPELINE.toml's [simulate] campaign, or one --path at --feed, into --out.

    Each run folder <path>_f<feed>_r<NN> holds raw/ (RTDE, Xsens, optical DAQ and tracker
    files), truth.parquet and run.toml; --out also gets campaign.json and pipeline.toml.

    \b
    Example:
      fusionctl simulate pipelines/demo.toml --out sim
      fusionctl simulate --path triangle --feed 150 --reps 3 --out sim -j 2
    """
    from fusionctl.config import load_toml, parse_set_pairs
    from fusionctl.errors import ConfigError
    from fusionctl.sim.campaign import simulate_campaign
    from fusionctl.sim.spec import parse_simulate
    from fusionctl.sim.spec import apply_overrides, single_path_spec

    overrides = parse_set_pairs(sets)
    if pipeline is not None:
        for opt, value in (("--path", path), ("--feed", feed), ("--reps", reps), ("--robot", robot)):
            if value is not None:
                raise ConfigError(f"{opt} cannot be combined with a pipeline file; edit its [simulate] table "
                                  "or use --set instead.", key=opt)
        doc = apply_overrides(load_toml(pipeline), overrides)
        spec = parse_simulate(doc, file=pipeline)
        if not overrides:   # copy the file as written; with --set (or --seed) pipeline.toml records the result
            spec = dataclasses.replace(spec, source_text=Path(pipeline).read_text(encoding="utf-8"))
    else:
        if path is None:
            raise ConfigError(f"give a PIPELINE.toml or --path ({', '.join(PATH_NAMES)}) with --feed.", key="--path")
        if feed is None:
            raise ConfigError("--path needs --feed MM_S (a positive number).", key="--feed")
        doc = apply_overrides({}, overrides)
        spec = single_path_spec(path, feed, 1 if reps is None else reps, seed=0 if seed is None else seed,
                                robot=robot or "ur5e", overrides=doc.get("simulate"))

    runs = simulate_campaign(spec, out, seed=seed if pipeline is not None else None, only=only,
                             overwrite=overwrite, jobs=resolve_jobs(jobs), progress=simulate_progress())
    if as_json:
        click.echo(json.dumps({"out": str(out), "runs": [str(r) for r in runs]}, indent=2))
        return
    for run in runs:
        click.echo(str(run))
