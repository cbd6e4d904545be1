"""instlod.harness: what LOD settings buy and cost on a scene (``instlod bench``, ``docs/tradeoff.md``).

:mod:`~instlod.harness.tradeoff` measures one setting along a camera path; :mod:`~instlod.harness.report`
turns measurements into rows and the table; :mod:`~instlod.harness.peers` runs the same scene in other
libraries; :mod:`~instlod.harness.plot` draws the trade (matplotlib, imported there only).  Imports the
runtime, never the bake side.
"""
