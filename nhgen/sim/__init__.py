"""Closed-loop simulation on the generated code (no SymPy).

* :mod:`nhgen.sim.loop` -- the shared zero-order-hold loop, resource bounds and measurement helpers;
* :mod:`nhgen.sim.plants` -- the USV (3.1)-(3.8) and the differential-drive robot with slip and sensors;
* :mod:`nhgen.sim.controllers` -- the generated laws with their supervisors, reference generators,
  obstacle avoidance and gain handling;
* :mod:`nhgen.sim.scenarios` -- the ``nhgen simulate`` scenarios of the thesis (Chapters 2 and 3);
* :mod:`nhgen.sim.plots` -- their figures;
* :mod:`nhgen.sim.output` -- ``--plot``/``--json`` handling and exit codes.

Plants and laws are loaded through :mod:`nhgen.runtime` from ``generated/``;
parameters, uncertainty bounds, limits, gains and supervisor settings come
from the bundles' manifests.  ``nhgen.sim.common``, ``usv``, ``usv_scenarios``,
``robot``, ``avoidance`` and ``robot_scenarios`` re-export the names of this
layout under their earlier import paths.
"""
