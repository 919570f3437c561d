"""Campaigns: a pipeline's stage graph over many runs, incremental, parallel and resumable.

``run_campaign(pipeline, root, jobs=..., executor="local"|"dask", scheduler=..., force=...)``
plans simulate -> ingest -> estimators -> evaluate -> report -> campaign report, skips every
stage whose manifest matches its inputs, config and the fusionctl version, and runs the
rest on local worker processes or a Dask cluster. See docs/campaign.md.
"""

# Re-exports only: no module of the package imports the package itself (no import cycle).
from fusionctl.campaign.runner import run_campaign
from fusionctl.campaign.summary import Summary
from fusionctl.campaign.tasks import StageFunctions, default_stages

__all__ = ["StageFunctions", "Summary", "default_stages", "run_campaign"]
