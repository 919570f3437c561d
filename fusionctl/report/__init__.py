"""Run and campaign reports: figures (matplotlib Agg), the rerun recording, Jinja2 pages.

Layered below the stages: run_loader and campaign_loader read a run or a campaign into the
model (model.py); run_figures, campaign_figures, recording and render draw it. The stage
that writes report/ is fusionctl.stages.report (report/* never imports it); see docs/report.md.
"""
