"""Clock offset and drift of every device against the robot controller's clock (arrays only).

Clock model (docs/timing.md), seconds::

    t_ref = t_dev + offset_s + drift_ppm * 1e-6 * (t_dev - epoch_device_s)

Modules, lowest first; import from them (this package re-exports nothing: importing a
submodule runs this file first, so a re-export here would make every sibling import a cycle):

    clock         the clock model: ClockEstimate, map_times_ns, TimingConfig
    conditioning  zero-phase low-pass and gridding of sampled signals
    xcorr         the coarse search: masked normalised cross-correlation, its peak
    spline        the fit's cubic spline of the reference (KnotSpline)
    gauss_newton  the bounded Gauss-Newton minimiser on summed normal equations
    refine        the offset/drift least-squares fit and its uncertainty
    reference     the robot's TCP motion on a uniform grid (ReferenceMotion)
    signals       per-device signals against that motion (DeviceSignals)
    estimate      estimate_clock (arrays) and estimate_device (one device stream)

Reading the streams/ tables, run.toml's [timing] and writing timing.json are the stage's:
fusionctl.stages.align. A one-hour recording is 1.8 M reference samples: the reference is
built in blocks and the fit's spline keeps 8 bytes a knot and column (docs/timing.md
"Memory"). No file I/O here.
"""
