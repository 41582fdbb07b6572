"""The cascade's prediction model in CasADi: the generated closed loop, differentiable in the SMC parameters.

One prediction step is the generated ``usv/tracking_smc`` CasADi function (3.33)-(3.56) driving the
generated ``usv/dynamics`` rhs (3.1)-(3.8): the law evaluated once and held over the step
(zero-order hold), one RK4 step of the rhs, the integral states I1 (3.35) and I2 (3.44) advanced
with their integrands held; with the propeller limits, the windup rule and the clipping of
:mod:`nhgen.sim.generic`.  This is the discretisation of :func:`nhgen.cascade.core.rollout` (the
numpy oracle).  The horizon is that step under ``Function.mapaccum``; the decision variables are
the logarithms of the tuned parameters, one column per block of the horizon (``nblocks`` equal
blocks, each parameter held within a block).

Outputs, for the outer optimiser: the position errors d_k = (x, y)_k - (xt, yt)(t_k) at every
prediction instant and at the horizon end (2, n + 1), the inputs u_k (2, n), the law's status (1, n)
and the final state and integrals; the Jacobian of (vec d, vec u) with respect to the log
parameters comes from CasADi's algorithmic differentiation (forward mode through the map).

Compiled with CasADi's C code generator and the host C compiler (``cc``), cached in
``<project>/build/cascade/`` under a key of both bundles' manifest hashes and the configuration;
without a compiler the CasADi virtual machine evaluates the same functions (``backend`` says which).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

#: bump when the graph built here changes (part of the cache key)
GRAPH_VERSION = 4
CC_FLAGS = ["-O2", "-fPIC", "-shared"]
TINY = 1e-150


def _cache_dir() -> Path:
    from .. import project
    return project.current().root / "build" / "cascade"


class ClosedLoopPrediction:
    """The predicted closed loop over ``nsteps`` steps of ``dt`` of a prepared scenario ``B``
    (:class:`nhgen.study.engine.Batch`), with the law parameters ``tuned_idx`` as decision variables
    in ``nblocks`` blocks.  ``compile``: True (C at -O2, VM fallback without a compiler), an
    optimisation flag such as "-O0" (a faster build), or False (VM)."""

    def __init__(self, B, tuned_idx, nsteps, dt, nblocks=1, compile=True):
        import casadi as ca

        from .. import runtime

        P = B.P
        self.n, self.dt, self.nb = int(nsteps), float(dt), int(nblocks)
        if not 1 <= self.nb <= self.n:
            raise ValueError("nblocks must be in [1, nsteps]")
        self.idx = [int(i) for i in tuned_idx]
        self.d = len(self.idx)
        self.cc_flags = [compile if isinstance(compile, str) else CC_FLAGS[0], *CC_FLAGS[1:]]
        self.limits = None if P["limits"] is None else np.asarray(P["limits"], dtype=float)
        self.fx, self.fy = P["follows"]
        law_mod = runtime.load_casadi(B.sc["model"], B.sc["controller"])
        dyn_mod = runtime.load_casadi(B.sc["model"], "dynamics")
        self.n_state, self.n_int = B.n, P["n_int"]
        self.n_lp, self.n_pp = len(B.law_names), len(P["pvec_arr"])
        key = {"law": law_mod.MANIFEST_SHA256, "dynamics": dyn_mod.MANIFEST_SHA256, "law_name": P["law_name"],
               "n": self.n, "dt": repr(self.dt), "nb": self.nb, "idx": self.idx,
               "limits": None if self.limits is None else [repr(v) for v in self.limits],
               "follows": [self.fx, self.fy], "version": GRAPH_VERSION, "casadi": ca.__version__, "cc": self.cc_flags}
        self.key = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
        self._build(ca, getattr(law_mod, P["law_name"]), dyn_mod.rhs)
        self.backend = "casadi-vm"
        self.note = "CasADi virtual machine (compile=False)"
        if compile:
            self._compile(ca)

    # ------------------------------------------------------------------ graph ---
    def _build(self, ca, law, rhs):
        n, dt, nx, ni = self.n, self.dt, self.n_state, self.n_int
        xI = ca.SX.sym("xI", nx + ni)
        tg = ca.SX.sym("target", law.size1_in(2))
        lp = ca.SX.sym("params", self.n_lp)
        pp = ca.SX.sym("plant", self.n_pp)
        x, I = xI[:nx], xI[nx:]
        # a state component exactly 0 (a start at rest) is read by the law as 1e-150: the drag terms
        # |vy|^(a2 - 1) of (3.44)-(3.56) have an infinite derivative at 0, and 0 * inf would make every
        # later derivative NaN; the value changes by less than 1e-100
        xl = ca.vertcat(*[ca.if_else(x[i] == 0, TINY, x[i]) for i in range(nx)])
        out = law(xl, I, tg, lp)                 # (3.33)-(3.56): input, surfaces, integrands, diagnostics, status
        u, s, integrand, status = out[0], out[1], out[2], out[-1]
        if self.limits is not None:
            lim = ca.DM(self.limits)
            k = min(u.numel(), integrand.numel())
            held = []
            for i in range(integrand.numel()):   # conditional integration (windup rule of nhgen.sim.generic)
                if i < k:
                    hold = ca.logic_and(ca.fabs(u[i]) >= lim[i] * (1 - 1e-9), ca.sign(s[i]) == ca.sign(integrand[i]))
                    held.append(ca.if_else(hold, 0.0, integrand[i]))
                else:
                    held.append(integrand[i])
            integrand = ca.vertcat(*held)
            u = ca.fmin(ca.fmax(u, -lim), lim)   # propeller limits |f| <= f_max, |T| <= T_max
        h2 = dt / 2.0                            # RK4 over the step, input held
        k1 = rhs(x, u, pp)[0]
        k2 = rhs(x + h2 * k1, u, pp)[0]
        k3 = rhs(x + h2 * k2, u, pp)[0]
        k4 = rhs(x + dt * k3, u, pp)[0]
        xn = x + dt / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
        pos = ca.vertcat(x[self.fx], x[self.fy])
        step = ca.Function("cascade_step", [xI, tg, lp, pp], [ca.vertcat(xn, I + dt * integrand), u, pos, status])
        roll = step.mapaccum("cascade_horizon", n)

        z = ca.MX.sym("z", self.d, self.nb)      # log parameters, one column per block
        xi0 = ca.MX.sym("xI0", nx + ni)
        TG = ca.MX.sym("TG", law.size1_in(2), n)
        POS = ca.MX.sym("POS", 2, n + 1)
        base = ca.MX.sym("base", self.n_lp)
        PP = ca.MX.sym("pp", self.n_pp)
        S = np.zeros((self.nb, n))
        for k in range(n):
            S[k * self.nb // n, k] = 1.0
        E = ca.mtimes(ca.exp(z), ca.DM(S))       # (d, n) parameter values at each step
        rows = [E[self.idx.index(r), :] if r in self.idx else ca.repmat(base[r], 1, n) for r in range(self.n_lp)]
        XI, U, XY, ST = roll(xi0, TG, ca.vertcat(*rows), ca.repmat(PP, 1, n))
        xend = XI[:, -1]
        D = ca.horzcat(XY, ca.vertcat(xend[self.fx], xend[self.fy])) - POS
        ins = [z, xi0, TG, POS, base, PP]
        names = ["z", "xI0", "TG", "POS", "base", "pp"]
        self.F = ca.Function("cascade_predict", ins, [D, U, ST, xend], names, ["D", "U", "status", "xI_end"])
        Jm = ca.jacobian(ca.vertcat(ca.vec(D), ca.vec(U)), ca.vec(z))
        self.J = ca.Function("cascade_predict_jac", ins, [D, U, ST, xend, Jm], names,
                             ["D", "U", "status", "xI_end", "jac"])

    def _compile(self, ca):
        from ..toolchain import ToolError, gcc

        try:
            cc = gcc.host_cc()
        except ToolError:
            self.note = "CasADi virtual machine: no host C compiler found"
            return
        def build(tmp, out):
            cg = ca.CodeGenerator(f"cascade_{self.key}.c", {"with_header": False})
            cg.add(self.F)
            cg.add(self.J)
            cg.generate(str(tmp) + os.sep)
            gcc.run([cc, *self.cc_flags, str(tmp / f"cascade_{self.key}.c"), "-o", str(out), "-lm"],
                    what="cc (cascade prediction)")

        try:
            so = gcc.cached_build(_cache_dir() / f"cascade_{self.key}.so", build)
        except ToolError as exc:
            self.note = f"CasADi virtual machine: the C build failed ({exc})"
            return
        self.F = ca.external("cascade_predict", str(so))
        self.J = ca.external("cascade_predict_jac", str(so))
        self.backend = "casadi-c"
        self.note = f"CasADi C code, {shutil.which(cc) or cc} {' '.join(self.cc_flags)}, cached {so.name}"

    # ------------------------------------------------------------------ calls ---
    def evaluate(self, z, xI0, TG, POS, base, pp, jac=False):
        """Numbers of the prediction at log parameters ``z`` (d, nb): dict D, U, status, xI_end (and jac)."""
        f = self.J if jac else self.F
        res = f(np.asarray(z, dtype=float).reshape(self.d, self.nb, order="F"), xI0, TG, POS, base, pp)
        out = {"D": res[0].full(), "U": res[1].full(), "status": res[2].full().ravel(),
               "xI_end": res[3].full().ravel()}
        if jac:
            out["jac"] = res[4].full()
        return out
