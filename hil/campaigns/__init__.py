"""Campaigns and experiments: many runs, their metrics and their reports.

Holds :mod:`hil.campaigns.sweep` (``hil sweep``: Monte-Carlo and grid campaigns on a
process pool or Dask) and :mod:`hil.campaigns.experiments` (the paper reproduction).

May import every room of :mod:`hil` but the CLI.
"""
