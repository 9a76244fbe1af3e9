"""Benchmarks: print throughput and wall-time figures (never asserted; see DEVELOPERS' standards).

Run: ``python -m psirl.analysis.benchmark`` (``--quick`` for fewer repeats, ``--only planning,maxent,sirl``).
``--scale`` runs the scale ladder instead: objectworld N x N with N^2/4 objects and 20 demos of
length 5 and N/2, for N in 10, 32, 64, 128 (``--sizes`` to choose); each (N, length) runs in its own process
so its peak resident memory is its own. Throughput is counted in *sample-state-horizon updates per second*
(samples x ascent steps x S x H per second), which is constant when the cost is linear in S x H.

A "gradient step" is one evaluation of the maxent likelihood gradient for one reward (one backward soft-VI
pass and one forward occupancy pass over the demo horizon); a batch of B rewards doing m steps counts B * m.
Timings are medians over repeats after a warm-up call; compile time is reported separately (first call
minus the median). Peak memory is the process's maximum resident set size.

One module per family of benchmarks:

- :mod:`~psirl.analysis.benchmark.planning`: soft value iteration and batched MaxEnt gradients (``planning``);
- :mod:`~psirl.analysis.benchmark.first_stage`: SIRL's batched first stage (``first_stage``);
- :mod:`~psirl.analysis.benchmark.fits`: whole MaxEnt / Deep MaxEnt and SIRL / DSIRL fits (``maxent``,
  ``sirl``), and a SIRL fit against the NumPy MaxEnt (``--numpy-maxent``);
- :mod:`~psirl.analysis.benchmark.birl`: BIRL's samplers (``birl``);
- :mod:`~psirl.analysis.benchmark.gpirl`: a GPIRL fit at 32x32 with 64 demos, and its objective's cost
  against MaxEnt's gradient (``gpirl``);
- :mod:`~psirl.analysis.benchmark.startup`: the command line's start-up time (``cli``);
- :mod:`~psirl.analysis.benchmark.deciding`: the bootstrap's cost per refit (``bootstrap``) and BROIL's linear
  program by world size and draws (``broil``);
- :mod:`~psirl.analysis.benchmark.ladder`: the scale ladder (``--scale``);
- :mod:`~psirl.analysis.benchmark.timing`: what they share (timing a call, peak memory, the paper's world).

The command line is in ``__main__`` (:func:`psirl.analysis.benchmark.__main__.main`).
"""
