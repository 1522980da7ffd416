"""CasADi + IPOPT direct collocation of the same optimal control problem (an independent
competitor and cross-check of ffjax).

The free-floating dynamics are written here again in CasADi symbolics from the kinetic
energy (spec §1, eq 19: satellite plus links, ``m v^2 / 2 + w^T I w / 2`` with the CoM
velocities as directional derivatives of the forward kinematics and the angular velocities
summed along the chain), not translated from ffjax's block mass matrix:
``M = d2T/dqd2``, ``C qd = (d(dT/dqd)/dq) qd - dT/dq``, ``Q = [0_base, u]`` (no satellite
wrench).  :func:`check_dynamics` compares ``M^{-1}(Q - C qd)`` with
``ffjax.dynamics.forward_dynamics`` at random states.

Transcription: Hermite-Simpson (separated form) on a uniform mesh of ``intervals``
intervals; decision variables are states, torques and accelerations at the nodes and
midpoints, with the dynamics imposed implicitly, ``M(q) a + C qd - Q(u) = 0``.  Cost
``int u^T u / 2`` by Simpson's rule; initial state fixed, end-effector position and velocity
at ``tf`` (spec §2).  The NLP is built once per system and mesh with ``[x0, goal]`` as
parameters, so a new pair costs only the IPOPT solve.  The initial guess is ffjax's
straight-line reference sampled on the mesh (accelerations from the forward dynamics).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from ffjax.system import System


def _skew(k):
    return np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])


def _rot(axis, c, s):
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1)) if axis == "z" else (
        ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c)) if axis == "y" else
        ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c)))


def _axis_angle(k, a):
    kk = _skew(k)
    return ca.DM(np.eye(3)) + ca.sin(a) * ca.DM(kk) + (1 - ca.cos(a)) * ca.DM(kk @ kk)


class CasadiModel:
    """Symbolic dynamics of a :class:`ffjax.system.System` (planar or spatial)."""

    def __init__(self, system: System):
        s = {k: np.asarray(getattr(system, k), dtype=float) for k in (
            "base_mass", "base_inertia", "mount", "link_masses", "link_inertias", "link_coms", "joint_axes", "link_vectors")}
        self.planar = bool(system.planar)
        n = s["link_masses"].shape[0]
        nb = 3 if self.planar else 6
        nq = nb + n
        self.n, self.nb, self.nq, self.n_task = n, nb, nq, 2 if self.planar else 3
        q, qd, u = ca.SX.sym("q", nq), ca.SX.sym("qd", nq), ca.SX.sym("u", n)
        if self.planar:
            r_s = ca.vertcat(q[0], q[1], 0)
            rot = _rot("z", ca.cos(q[2]), ca.sin(q[2]))
            w = ca.vertcat(0, 0, qd[2])
        else:
            psi, th, ph = q[3], q[4], q[5]
            rz, ry, rx = _rot("z", ca.cos(psi), ca.sin(psi)), _rot("y", ca.cos(th), ca.sin(th)), _rot("x", ca.cos(ph), ca.sin(ph))
            r_s = q[0:3]
            rot = rz @ ry @ rx
            ez = ca.DM([0, 0, 1])
            e = ca.horzcat(ez, rz[:, 1], (rz @ ry)[:, 0])  # omega = E(Theta) Theta_dot (Z-Y-X)
            w = e @ qd[3:6]
        theta, thetad = q[nb:], qd[nb:]
        v_s = ca.jtimes(r_s, q, qd)
        kin = 0.5 * s["base_mass"] * ca.dot(v_s, v_s) + 0.5 * ca.dot(w, rot @ ca.DM(s["base_inertia"]) @ rot.T @ w)
        point = r_s + rot @ ca.DM(s["mount"])
        for i in range(n):
            k = s["joint_axes"][i]
            w = w + (rot @ ca.DM(k)) * thetad[i]
            rot = rot @ _axis_angle(k, theta[i])
            com = point + rot @ ca.DM(s["link_coms"][i])
            vc = ca.jtimes(com, q, qd)
            kin += 0.5 * s["link_masses"][i] * ca.dot(vc, vc) + 0.5 * ca.dot(w, rot @ ca.DM(s["link_inertias"][i]) @ rot.T @ w)
            point = point + rot @ ca.DM(s["link_vectors"][i])
        mass = ca.hessian(kin, qd)[0]
        dt_dqd = ca.gradient(kin, qd)
        bias = ca.jtimes(dt_dqd, q, qd) - ca.gradient(kin, q)
        force = ca.vertcat(ca.SX.zeros(nb), u)
        self.mass = ca.Function("M", [q], [ca.substitute(mass, qd, ca.SX.zeros(nq))])
        self.bias = ca.Function("b", [q, qd], [bias])
        self.forward = ca.Function("fd", [q, qd, u], [ca.solve(mass, force - bias)])
        a = ca.SX.sym("a", nq)
        self.implicit = ca.Function("implicit", [q, qd, u, a], [mass @ a + bias - force])
        ee = point[: self.n_task]
        self.ee = ca.Function("ee", [q, qd], [ee, ca.jtimes(ee, q, qd)])
        self.kinetic = ca.Function("T", [q, qd], [kin])


def check_dynamics(system: System, model: CasadiModel, n: int = 20, seed: int = 0, pitch_bound: float = np.pi) -> dict:
    """Max relative difference of M^{-1}(Q - C qd) (CasADi) and ffjax's forward_dynamics
    (and of the mass matrices) at ``n`` random states (angles uniform in [-pi, pi]; a
    spatial base's pitch within ``pitch_bound``: at +-pi/2 the Z-Y-X rate matrix is
    singular and M in q_dot ill-conditioned, which magnifies round-off in the solve)."""
    import jax.numpy as jnp

    from ffjax.dynamics import forward_dynamics, mass_matrix

    rng = np.random.default_rng(seed)
    err_fd = err_m = 0.0
    for _ in range(n):
        q = rng.uniform(-np.pi, np.pi, model.nq)
        if not model.planar:
            q[4] = rng.uniform(-pitch_bound, pitch_bound)
        qd = rng.normal(size=model.nq)
        u = rng.normal(size=model.n)
        a_ca = np.asarray(model.forward(q, qd, u)).ravel()
        a_fx = np.asarray(forward_dynamics(system, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(u)))
        err_fd = max(err_fd, np.max(np.abs(a_ca - a_fx)) / max(1.0, np.max(np.abs(a_fx))))
        m_ca = np.asarray(model.mass(q))
        m_fx = np.asarray(mass_matrix(system, jnp.asarray(q)))
        err_m = max(err_m, np.max(np.abs(m_ca - m_fx)) / np.max(np.abs(m_fx)))
    return dict(states=n, pitch_bound=float(pitch_bound), max_rel_err_forward_dynamics=float(err_fd), max_rel_err_mass_matrix=float(err_m))


class Collocation:
    """Hermite-Simpson NLP for one system, mesh and duration; ``solve(x0, goal, guess)``."""

    def __init__(self, model: CasadiModel, duration: float, intervals: int, tol: float = 1e-10, max_iter: int = 500,
                 expand: bool = True):
        t0 = time.perf_counter()
        self.model, self.duration, self.intervals = model, float(duration), intervals
        nq, n, nt = model.nq, model.n, model.n_task
        nx = 2 * nq
        N, h = intervals, float(duration) / intervals
        X, XM = ca.MX.sym("X", nx, N + 1), ca.MX.sym("XM", nx, N)
        U, UM = ca.MX.sym("U", n, N + 1), ca.MX.sym("UM", n, N)
        A, AM = ca.MX.sym("A", nq, N + 1), ca.MX.sym("AM", nq, N)
        par = ca.MX.sym("p", nx + nt)
        x0, goal = par[:nx], par[nx:]
        imp_n = model.implicit.map(N + 1)
        imp_m = model.implicit.map(N)
        F = ca.vertcat(X[nq:, :], A)
        FM = ca.vertcat(XM[nq:, :], AM)
        g = [X[:, 0] - x0,
             ca.vec(imp_n(X[:nq, :], X[nq:, :], U, A)),
             ca.vec(imp_m(XM[:nq, :], XM[nq:, :], UM, AM)),
             ca.vec(XM - 0.5 * (X[:, :-1] + X[:, 1:]) - h / 8 * (F[:, :-1] - F[:, 1:])),
             ca.vec(X[:, 1:] - X[:, :-1] - h / 6 * (F[:, :-1] + 4 * FM + F[:, 1:]))]
        pos, vel = model.ee(X[:nq, N], X[nq:, N])
        g += [pos - goal, vel]
        L = 0.5 * ca.sum1(U**2)
        LM = 0.5 * ca.sum1(UM**2)
        cost = h / 6 * (ca.sum2(L[:, :-1]) + 4 * ca.sum2(LM) + ca.sum2(L[:, 1:]))
        self._blocks = [X, XM, U, UM, A, AM]
        w = ca.vertcat(*[ca.vec(b) for b in self._blocks])
        gg = ca.vertcat(*g)
        self.n_var, self.n_con = int(w.shape[0]), int(gg.shape[0])
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": tol, "ipopt.max_iter": max_iter,
                "ipopt.sb": "yes", "expand": expand}
        self.solver = ca.nlpsol("hs", "ipopt", {"x": w, "f": cost, "g": gg, "p": par}, opts)
        self.build_s = time.perf_counter() - t0
        self.t = np.linspace(0.0, self.duration, N + 1)
        self.tm = 0.5 * (self.t[:-1] + self.t[1:])

    def guess(self, t, q, qd, u) -> np.ndarray:
        """Decision vector from trajectory samples (sorted ``t``, repeated times allowed)."""
        def interp(tt, v):
            return np.stack([np.interp(tt, t, v[:, j]) for j in range(v.shape[1])])  # (dim, len)

        fd = self.model.forward.map(len(self.t))
        fdm = self.model.forward.map(len(self.tm))
        blocks = []
        for tt, f in ((self.t, fd), (self.tm, fdm)):
            qq, vv, uu = interp(tt, q), interp(tt, qd), interp(tt, u)
            blocks.append((np.vstack([qq, vv]), uu, np.asarray(f(qq, vv, uu))))
        (xn, un, an), (xm, um, am) = blocks
        return np.concatenate([b.ravel(order="F") for b in (xn, xm, un, um, an, am)])

    def solve(self, x0, goal, w0) -> dict:
        t0 = time.perf_counter()
        r = self.solver(x0=w0, p=np.concatenate([x0, goal]), lbg=0, ubg=0)
        wall = time.perf_counter() - t0
        st = self.solver.stats()
        return dict(cost=float(r["f"]), success=bool(st["success"]), status=st["return_status"],
                    iterations=int(st["iter_count"]), solve_s=wall, w=np.asarray(r["x"]).ravel(),
                    lam_g=np.asarray(r["lam_g"]).ravel())

    def costate_guess(self, lam_g) -> np.ndarray:
        """``[lam(t0), nu]`` in ffjax's convention from IPOPT's multipliers (CasADi's
        Lagrangian is ``f + lam_g^T g``): ``lam(t0) = dJ*/dx0 = -`` the multiplier of
        ``X_0 - x0 = 0``; ``nu`` = the multipliers of ``psi = 0`` (the discrete
        transversality ``lam(tf) = -lam_defect(N-1) = (d psi/dx)^T nu``)."""
        nx, nt = 2 * self.model.nq, self.model.n_task
        return np.concatenate([-lam_g[:nx], lam_g[-2 * nt:]])

    def defect_costates(self, lam_g) -> np.ndarray:
        """Costate estimates on the intervals (N, 2 n_q), at the interval midpoints ``tm``:
        minus the multipliers of the node defects ``X_{k+1} - X_k - h/6 (...) = 0`` (the
        discrete adjoint, first-order accurate in h)."""
        nq, N = self.model.nq, self.intervals
        nx = 2 * nq
        k = nx + nq * (N + 1) + nq * N + nx * N
        return -lam_g[k:k + nx * N].reshape(N, nx)

    def unpack(self, w) -> dict:
        out, k = {}, 0
        for name, b in zip(("X", "XM", "U", "UM", "A", "AM"), self._blocks):
            sz = b.shape[0] * b.shape[1]
            out[name] = w[k:k + sz].reshape(b.shape, order="F")
            k += sz
        return out
