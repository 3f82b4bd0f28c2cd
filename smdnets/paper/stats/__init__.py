"""The statistics of the companion, each rule fixed in code before the results it judges.

- :mod:`smdnets.paper.stats.verdicts`: a paired comparison -> *held*, *not held* or
  *inconclusive*;
- :mod:`smdnets.paper.stats.sizing`: seeds and test pairs of the reference plan from a pilot's
  spread;
- :mod:`smdnets.paper.stats.convergence`: whether a row's training is done, read from that row
  alone.
"""

__all__ = []
