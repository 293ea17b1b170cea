"""Campaigns: N trials of a scenario, their statistics and figures (chapter 5), and
``ground campaign``, which flies them on a platform and builds the same report from
its logs.

- :mod:`ground.campaign.stats`: the statistics of N trials and the outputs (shared
  with ``hil campaign``);
- :mod:`ground.campaign.figures`: chapter 5's figures;
- :mod:`ground.campaign.fromlogs`: a trial's series from a collected onboard log;
- :mod:`ground.campaign.runner`: the trials back to back on a platform, the return to
  the start between them.
"""
