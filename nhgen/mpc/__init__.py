"""Nonlinear model predictive control (thesis Chapter 4) on the generated CasADi model.

* :mod:`nhgen.mpc.vehicle`   -- the prediction model: generated ``rhs``, parameters and input limits from
  the model file;
* :mod:`nhgen.mpc.ocp`       -- multiple shooting with RK4, move blocking, least-squares cost, bounds;
* :mod:`nhgen.mpc.solvers`   -- SQP real-time iteration (CasADi ``conic`` QP plugins) and IPOPT;
* :mod:`nhgen.mpc.reference` -- setpoint and target-path references, the feasible first guess, the
  closed-loop figures of merit;
* :mod:`nhgen.mpc.controller` -- warm start by shifting, fallback, timing;
* :mod:`nhgen.mpc.scenarios`, :mod:`nhgen.mpc.cli` -- ``nhgen simulate usv-mpc`` and ``usv-mpc-compare``.

See docs/mpc.md.
"""
from .controller import MpcController
from .ocp import Ocp, Weights, default_weights, parse_blocks
from .solvers import IpoptSolver, RtiSolver
from .vehicle import Vehicle, load_vehicle

__all__ = ["MpcController", "Ocp", "Weights", "default_weights", "parse_blocks", "IpoptSolver", "RtiSolver",
           "Vehicle", "load_vehicle"]
