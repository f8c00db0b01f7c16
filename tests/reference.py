"""Independent numpy/scipy reference implementation of the smart-fin model.

This module is written from ``docs/model.md`` (the model as pinned down, cited below as
"MODEL §N") and the paper of Mani, Singh, Parimi, Yim & Trabia, "Adaptive
Control of a Projectile Fin Using Piezoelectric Elastic Beam" (cited as "eq N").
It deliberately imports nothing from ``jaxfin``: it exists so that the tests and
benchmarks of ``jaxfin`` have an independent path to compare against.

Only numpy and scipy are used.

Units are SI throughout: m, kg, s, N, V, rad.  Angles given "in degrees" are
converted to radians on entry (``theta_cmd_deg``, ``alpha_deg``).

Public functions
----------------
section_properties(p)                      MODEL §1, eq (2)
fem_matrices(p)                            MODEL §2, eqs (3)-(12)
aero_default(alpha_deg)                    MODEL §3, eq (14)
modal(p, m_a0, p_a)                        MODEL §4, eqs (17)-(19)
closed_loop_physical(p, m_a0, p_a, ctrl, t_eval, ...)     MODEL §6, physical coords
closed_loop_modal_numpy(p, m_a0, p_a, ctrl, t_eval, ...)  MODEL §6, modal coords
closed_loop_metrics(p, m_a0, p_a, ctrl, T, ...)           ISE θ and peak |u| from the dense solution
static_voltage(p, m_a0, p_a, theta_cmd_deg)               the voltage that holds θ_cmd at rest
cantilever_frequencies_analytic(EI, rhoA, L, n_modes, tip_inertia_J, tip_mass)
static_tip_deflection_moment(M, EI, L), static_tip_slope_moment(M, EI, L)
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import scipy.linalg
import scipy.optimize
from scipy.integrate import solve_ivp

__all__ = [
    "PAPER",
    "CTRL_PAPER",
    "params",
    "section_properties",
    "fem_matrices",
    "aero_default",
    "modal",
    "closed_loop_physical",
    "closed_loop_modal_numpy",
    "closed_loop_metrics",
    "static_voltage",
    "cantilever_frequency_equation",
    "cantilever_frequencies_analytic",
    "static_tip_deflection_moment",
    "static_tip_slope_moment",
]

# ---------------------------------------------------------------------------
# Parameters (MODEL §1 table, paper §IV)
# ---------------------------------------------------------------------------

#: Paper values (MODEL §1).  ``J_f`` is NOT given in the paper; 2.0e-4 kg m^2 is
#: the value inferred in MODEL §1 so that mu* = min 2 zeta omega_i ~ 0.50 at
#: alpha = -10 deg ("the minimum value of mu obtained is 0.5").
PAPER: dict[str, Any] = dict(
    rho_b=8300.0,  # kg/m^3, substrate density
    rho_p=7500.0,  # kg/m^3, piezo density
    E_b=70.0e9,  # Pa, substrate Young's modulus
    E_p=63.0e9,  # Pa, piezo Young's modulus
    L=0.140,  # m, beam length (also fin lever arm)
    b=0.025,  # m, width
    h_b=0.5e-3,  # m, substrate thickness
    h_p=0.127e-3,  # m, piezo thickness
    d31=1.8e-10,  # m/V, piezo strain constant
    J_f=2.0e-4,  # kg m^2, fin inertia (inferred default, see above)
    n_elements=5,  # number of finite elements
    zeta=0.005,  # modal damping ratio (scalar or per-mode array)
)

#: Paper controller values (MODEL §6).
CTRL_PAPER: dict[str, Any] = dict(
    mu=0.5,  # 1/s, output y = theta_dot + mu theta
    Gamma=5.0e6,  # adaptation gain (scalar -> Gamma * I3, or 3x3)
    Gamma_p=0.0,  # proportional gain (scalar -> * I3, or 3x3)
    nu0=(-10.0, 0.0, 0.0),  # initial nu_hat
    deadzone=0.0,  # delta: nu_hat_dot = 0 when |y_tilde| <= delta
    theta_cmd_deg=10.0,  # deg, commanded fin angle
    A_m=-6.0,
    B_m=6.0,
    C_m=1.0,
    reference="paper",  # "paper" or "angle" (MODEL §6)
)


def params(p: Mapping[str, Any] | None = None, **overrides: Any) -> dict[str, Any]:
    """Return ``PAPER`` updated with ``p`` and keyword ``overrides``."""
    out = dict(PAPER)
    if p is not None:
        out.update(p)
    out.update(overrides)
    return out


def _ctrl(ctrl: Mapping[str, Any] | None) -> dict[str, Any]:
    out = dict(CTRL_PAPER)
    if ctrl is not None:
        out.update(ctrl)
    return out


# ---------------------------------------------------------------------------
# MODEL §1: section properties
# ---------------------------------------------------------------------------


def section_properties(p: Mapping[str, Any] | None = None) -> dict[str, float]:
    """Equivalent two-layer section (MODEL §1, eq 2).

    Returns
    -------
    dict with
      ``EI``   [N m^2]  bending stiffness about the composite neutral axis,
      ``rhoA`` [kg/m]   mass per unit length, b (rho_b h_b + rho_p h_p),
      ``c``    [N m/V]  piezo moment per volt, eq (2) as printed,
      ``z_n``  [m]      neutral-axis height above the substrate's bottom face.

    Paper values give EI ~ 0.03450, rhoA ~ 0.12756, c ~ -7.234e-5.
    """
    p = params(p)
    rho_b, rho_p = float(p["rho_b"]), float(p["rho_p"])
    E_b, E_p = float(p["E_b"]), float(p["E_p"])
    b, h_b, h_p = float(p["b"]), float(p["h_b"]), float(p["h_p"])
    d31 = float(p["d31"])

    rhoA = b * (rho_b * h_b + rho_p * h_p)
    z_b = 0.5 * h_b  # substrate mid-plane
    z_p = h_b + 0.5 * h_p  # piezo mid-plane
    z_n = (E_b * h_b * z_b + E_p * h_p * z_p) / (E_b * h_b + E_p * h_p)
    EI = b * (
        E_b * (h_b**3 / 12.0 + h_b * (z_b - z_n) ** 2)
        + E_p * (h_p**3 / 12.0 + h_p * (z_p - z_n) ** 2)
    )
    # eq (2), as printed
    c = -d31 * (h_p + h_b) / 2.0 * (E_p * h_b * E_b) / (E_p * h_p + E_b * h_b) * b
    return dict(EI=EI, rhoA=rhoA, c=c, z_n=z_n)


# ---------------------------------------------------------------------------
# MODEL §2: finite elements
# ---------------------------------------------------------------------------


def _element_matrices(EI: float, rhoA: float, Le: float):
    """Hermite cubic Euler-Bernoulli element, local DOFs (w_i, phi_i, w_i+1, phi_i+1).

    Consistent mass rhoA Le/420 [...] and stiffness EI/Le^3 [...] (eqs 5, 8).
    """
    l = Le
    Me = (rhoA * l / 420.0) * np.array(
        [
            [156.0, 22.0 * l, 54.0, -13.0 * l],
            [22.0 * l, 4.0 * l * l, 13.0 * l, -3.0 * l * l],
            [54.0, 13.0 * l, 156.0, -22.0 * l],
            [-13.0 * l, -3.0 * l * l, -22.0 * l, 4.0 * l * l],
        ]
    )
    Ke = (EI / l**3) * np.array(
        [
            [12.0, 6.0 * l, -12.0, 6.0 * l],
            [6.0 * l, 4.0 * l * l, -6.0 * l, 2.0 * l * l],
            [-12.0, -6.0 * l, 12.0, -6.0 * l],
            [6.0 * l, 2.0 * l * l, -6.0 * l, 4.0 * l * l],
        ]
    )
    return Me, Ke


def fem_matrices(p: Mapping[str, Any] | None = None):
    """Assembled, clamped FE model  M q'' + K q = B0 u  (MODEL §2, eqs 3-12).

    q = (w_2, phi_2, ..., w_{n+1}, phi_{n+1}) in R^{2n}  [m, rad]; node 1 clamped.

    * The fin inertia J_f/L^2 [kg] is added to M at w_{n+1} (eqs 9, 11).
    * Piezo input: each element gets the generalized force -(int N'' dx) c u with
      int_0^Le N'' dx = (0, -1, 0, +1) (MODEL §2 corrects the printed sign of B_i).
      After assembly, B0 = -c e_{phi_{n+1}} [N m/V]: a pure tip moment |c| u.

    Returns
    -------
    M [kg-ish, 2n x 2n], K [2n x 2n], B0 [2n]
    """
    p = params(p)
    sp = section_properties(p)
    n = int(p["n_elements"])
    L = float(p["L"])
    Le = L / n
    Me, Ke = _element_matrices(sp["EI"], sp["rhoA"], Le)
    ndof = 2 * (n + 1)
    Mg = np.zeros((ndof, ndof))
    Kg = np.zeros((ndof, ndof))
    Bg = np.zeros(ndof)
    be = -np.array([0.0, -1.0, 0.0, 1.0]) * sp["c"]  # per-element load per volt
    for i in range(n):
        s = slice(2 * i, 2 * i + 4)
        Mg[s, s] += Me
        Kg[s, s] += Ke
        Bg[s] += be
    M = Mg[2:, 2:].copy()
    K = Kg[2:, 2:].copy()
    B0 = Bg[2:].copy()
    M[2 * n - 2, 2 * n - 2] += float(p["J_f"]) / L**2
    # interior moments cancel up to round-off; make it exact.
    B0[np.abs(B0) < 1e-12 * abs(sp["c"])] = 0.0
    return M, K, B0


def _estar(n: int) -> np.ndarray:
    """Unit vector on w_{n+1} (the (2n-1)-th entry, 1-based; eq 14)."""
    e = np.zeros(2 * n)
    e[2 * n - 2] = 1.0
    return e


# ---------------------------------------------------------------------------
# MODEL §3: aerodynamics
# ---------------------------------------------------------------------------

_CFD_POINTS = ((-10.0, -0.005, 0.0263), (10.0, 0.005, -0.0286))  # (alpha deg, m_a0, p_a)


def aero_default(alpha_deg: float):
    """Default aerodynamic coefficients, MODEL §3 / eq (14).

    The straight line (in alpha [deg]) through the two CFD points
    (alpha=-10: m_a0=-0.005 N m, p_a=+0.0263 N m/rad;
     alpha=+10: m_a0=+0.005 N m, p_a=-0.0286 N m/rad), i.e.
    p_a = -0.001150 - 0.002745 alpha, m_a0 = 0.0005 alpha.

    Returns (m_a0 [N m], p_a [N m/rad]).
    """
    (a1, m1, p1), (a2, m2, p2) = _CFD_POINTS
    s = (float(alpha_deg) - a1) / (a2 - a1)
    return m1 + s * (m2 - m1), p1 + s * (p2 - p1)


# ---------------------------------------------------------------------------
# MODEL §4: modal model
# ---------------------------------------------------------------------------


def _aero_stiffness(K: np.ndarray, p_a: float, L: float) -> np.ndarray:
    n2 = K.shape[0]
    e = _estar(n2 // 2)
    return K - (float(p_a) / L**2) * np.outer(e, e)


def modal(p: Mapping[str, Any] | None, m_a0: float, p_a: float) -> dict[str, Any]:
    """Mass-normalised modal model (MODEL §4, eqs 17-19).

    Solves K_m v = omega^2 M v with K_m = K - (p_a/L^2) e* e*^T via
    ``scipy.linalg.eigh`` (V^T M V = I), ordered by omega.  Eigenvector signs are
    fixed so that c0_i >= 0 (a convention of this reference only; c0_i b1_i is
    sign independent).

    Returns dict
      omega [rad/s] (2n,), V (2n, 2n), b1 = V^T B0 [1/(V s^2) in modal units],
      c0 = e*^T V / L, d = V^T (e*/L) m_a0, zeta (2n,),
      plus extras: mu_star = min 2 zeta_i omega_i [1/s], cb = c0*b1, K_m, M, K, B0.
    """
    p = params(p)
    n = int(p["n_elements"])
    L = float(p["L"])
    M, K, B0 = fem_matrices(p)
    Km = _aero_stiffness(K, p_a, L)
    w2, V = scipy.linalg.eigh(Km, M)
    order = np.argsort(w2)
    w2, V = w2[order], V[:, order]
    if np.any(w2 <= 0):
        raise ValueError(f"non-positive eigenvalue(s) of (K_m, M): {w2[w2 <= 0]}")
    omega = np.sqrt(w2)
    e = _estar(n)
    sgn = np.where(e @ V < 0, -1.0, 1.0)
    V = V * sgn
    b1 = V.T @ B0
    c0 = (e @ V) / L
    d = V.T @ (e / L) * float(m_a0)
    zeta = np.broadcast_to(np.asarray(p["zeta"], dtype=float), omega.shape).copy()
    return dict(
        omega=omega,
        V=V,
        b1=b1,
        c0=c0,
        d=d,
        zeta=zeta,
        mu_star=float(np.min(2.0 * zeta * omega)),
        cb=c0 * b1,
        K_m=Km,
        M=M,
        K=K,
        B0=B0,
    )


# ---------------------------------------------------------------------------
# MODEL §6: closed loop
# ---------------------------------------------------------------------------


def _mat3(g) -> np.ndarray:
    g = np.asarray(g, dtype=float)
    if g.ndim == 0:
        return float(g) * np.eye(3)
    if g.shape != (3, 3):
        raise ValueError(f"gain must be scalar or 3x3, got shape {g.shape}")
    return g.copy()


def _reference_coeffs(c: Mapping[str, Any]):
    """Return (u_m, ym_x, ym_u): u_m and y_m = ym_x * x_m + ym_u * u_m (MODEL §6).

    "paper": u_m = mu * theta_cmd,  y_m = C_m x_m.
    "angle": u_m = theta_cmd,       y_m = (A_m + mu) x_m + B_m u_m
             (theta_m = x_m; y_m = theta_m_dot + mu theta_m; C_m is not used).
    """
    mu = float(c["mu"])
    th = math.radians(float(c["theta_cmd_deg"]))
    ref = c["reference"]
    if ref == "paper":
        return mu * th, float(c["C_m"]), 0.0
    if ref == "angle":
        return th, float(c["A_m"]) + mu, float(c["B_m"])
    raise ValueError(f"reference must be 'paper' or 'angle', got {ref!r}")


class _Loop:
    """Closed loop  z' = f(z)  for a generic 'second-order plant + MRAC' structure.

    Plant (N coordinates r, velocities s):  r'' = -Kd r - Cd s + bu u + f0,
    fin angle theta = g . r, theta_dot = g . s.  Used with
      physical:  Kd = M^-1 K_m,  Cd = M^-1 C,  bu = M^-1 B0,  f0 = M^-1 e* m_a0 / L,
                 g = e*/L
      modal:     Kd = diag(omega^2), Cd = diag(2 zeta omega), bu = b1, f0 = d, g = c0.
    State z = (r, s, nu_hat(3), x_m).

    The affine part is precomputed in one (N4 x N4) matrix so that each RHS call is
    one mat-vec plus a handful of scalar operations (the "strong baseline").
    """

    def __init__(self, Kd, Cd, bu, f0, g, c):
        N = Kd.shape[0]
        self.N = N
        mu = float(c["mu"])
        self.Gam = _mat3(c["Gamma"])
        self.Gp = _mat3(c["Gamma_p"])
        self.Gp_sym = self.Gp + self.Gp.T
        self.has_gp = bool(np.any(self.Gp != 0.0))
        self.delta = float(c["deadzone"])
        self.u_m, ym_x, ym_u = _reference_coeffs(c)
        A_m, B_m = float(c["A_m"]), float(c["B_m"])
        nz = 2 * N + 4
        self.nz = nz
        self.i_nu = slice(2 * N, 2 * N + 3)
        self.i_xm = 2 * N + 3

        # y_tilde = w . z + w0   (affine)
        w = np.zeros(nz)
        w[:N] = -mu * g
        w[N : 2 * N] = -g
        w[self.i_xm] = ym_x
        self.w = w
        self.w0 = ym_u * self.u_m

        # affine part of z' (everything except the u and nu_hat_dot terms)
        A = np.zeros((nz, nz))
        A[:N, N : 2 * N] = np.eye(N)
        A[N : 2 * N, :N] = -Kd
        A[N : 2 * N, N : 2 * N] = -Cd
        A[self.i_xm, self.i_xm] = A_m
        self.A = A
        a0 = np.zeros(nz)
        a0[N : 2 * N] = f0
        a0[self.i_xm] = B_m * self.u_m
        self.a0 = a0
        self.bu = np.asarray(bu, dtype=float).copy()
        self.g = np.asarray(g, dtype=float).copy()
        self.mu = mu
        self.ym_x, self.ym_u = ym_x, ym_u

        # dPhi/dz (3 x nz): row0 = w, row1 = e_xm, row2 = 0
        dPhi = np.zeros((3, nz))
        dPhi[0] = w
        dPhi[1, self.i_xm] = 1.0
        self.dPhi = dPhi
        self.ev_calls = 0

    # -- pieces -------------------------------------------------------------
    def _phi_u(self, z):
        yt = self.w @ z + self.w0
        phi = np.array([yt, z[self.i_xm], self.u_m])
        nu = z[self.i_nu]
        u = nu @ phi
        if self.has_gp:
            u += yt * (phi @ self.Gp @ phi)  # nu_p^T Phi, nu_p = Gamma_p Phi y_tilde
        return yt, phi, u

    def rhs(self, t, z):
        N = self.N
        yt, phi, u = self._phi_u(z)
        dz = self.A @ z
        dz += self.a0
        dz[N : 2 * N] += self.bu * u
        if abs(yt) > self.delta:
            dz[self.i_nu] = self.Gam @ (phi * yt)
        return dz

    def jac(self, t, z):
        N = self.N
        yt, phi, u = self._phi_u(z)
        nu = z[self.i_nu]
        # du/dz = Phi^T dnu/dz + nu^T dPhi/dz  (+ Gamma_p terms)
        coef = nu.copy()
        du = np.zeros(self.nz)
        if self.has_gp:
            coef = coef + yt * (self.Gp_sym @ phi)
            du += (phi @ self.Gp @ phi) * self.w
        du += coef @ self.dPhi
        du[self.i_nu] += phi
        J = self.A.copy()
        J[N : 2 * N] += np.outer(self.bu, du)
        if abs(yt) > self.delta:
            # d(Gamma Phi yt)/dz = Gamma (Phi w^T + yt dPhi)
            J[self.i_nu] = self.Gam @ (np.outer(phi, self.w) + yt * self.dPhi)
        return J

    def z0(self, nu0):
        z = np.zeros(self.nz)
        z[self.i_nu] = np.asarray(nu0, dtype=float)
        return z

    def outputs(self, Z):
        """Z: (nz, n_t) -> dict of signals."""
        N = self.N
        r, s = Z[:N], Z[N : 2 * N]
        theta = self.g @ r
        theta_dot = self.g @ s
        nu = Z[self.i_nu]
        xm = Z[self.i_xm]
        y_m = self.ym_x * xm + self.ym_u * self.u_m
        yt = self.w @ Z + self.w0
        phi = np.vstack([yt, xm, np.full_like(xm, self.u_m)])
        u = np.sum(nu * phi, axis=0)
        if self.has_gp:
            u = u + yt * np.einsum("it,ij,jt->t", phi, self.Gp, phi)
        return dict(
            theta=theta,
            theta_dot=theta_dot,
            u=u,
            nu=nu.T.copy(),
            x_m=xm.copy(),
            y_tilde=yt,
            y_m=y_m,
            y=theta_dot + self.mu * theta,
            u_m=self.u_m,
        )


def _solve(loop: _Loop, nu0, t_eval, rtol, atol, method, max_step=np.inf):
    t_eval = np.asarray(t_eval, dtype=float)
    t_span = (0.0, float(t_eval[-1]))
    kw = dict(rtol=rtol, atol=atol, method=method, t_eval=t_eval, max_step=max_step)
    if method in ("Radau", "BDF", "LSODA"):
        kw["jac"] = loop.jac
    sol = solve_ivp(loop.rhs, t_span, loop.z0(nu0), **kw)
    out = loop.outputs(sol.y)
    out.update(
        t=sol.t,
        nfev=int(sol.nfev),
        njev=int(sol.njev),
        nlu=int(sol.nlu),
        success=bool(sol.success),
        message=sol.message,
        z=sol.y.T.copy(),
    )
    return out


def closed_loop_physical(
    p: Mapping[str, Any] | None,
    m_a0: float,
    p_a: float,
    ctrl: Mapping[str, Any] | None,
    t_eval,
    rtol: float = 1e-7,
    atol: float = 1e-10,
    method: str = "Radau",
) -> dict[str, Any]:
    """Closed loop of MODEL §6 simulated in PHYSICAL coordinates (q, q_dot).

    Tolerances: the physical form is much worse conditioned than the modal one
    (M^-1 K_m has entries ~1e10 acting on all of q, so the RHS carries rounding
    noise ~1e-16*|M^-1 K_m||q| that is above atol = 1e-12 on the velocities).
    Radau at rtol=1e-10/atol=1e-12 then needs ~1e6 RHS calls per simulated second,
    and even rtol=1e-8/atol=1e-11 did not finish a 10-s run in 500 s.  The default
    rtol=1e-7, atol=1e-10 runs 10 s in ~2 s CPU and agrees with the tight
    (1e-10/1e-12) modal solve to ~1e-10 rad in theta over 1 s (9.310422 deg at 6 s,
    9.890532 deg at 10 s, identical to 6 digits).

    Plant:  M q'' + C q' + K_m q = B0 u + (e*/L) m_a0        (eq 15 + damping)
    with the modal damping matrix C = M V diag(2 zeta_i omega_i) V^T M, which is
    exactly the damping that the modal model (eq 19) adds.  theta = w_{n+1}/L.
    Controller (eqs 20-41, MODEL §6): reference x_m' = A_m x_m + B_m u_m,
    y = theta' + mu theta, y_tilde = y_m - y, Phi = (y_tilde, x_m, u_m),
    nu_p = Gamma_p Phi y_tilde, u = nu_hat.Phi + nu_p.Phi,
    nu_hat' = Gamma Phi y_tilde  (0 if |y_tilde| <= deadzone).
    Starts at rest, x_m(0) = 0, nu_hat(0) = nu0.  The analytic Jacobian is passed
    to implicit solvers (Radau, BDF, LSODA).

    ``ctrl`` keys (defaults CTRL_PAPER): mu, Gamma, Gamma_p, nu0, deadzone,
    theta_cmd_deg, A_m, B_m, C_m, reference ("paper" | "angle").

    Returns dict: t [s], theta [rad], theta_dot [rad/s], u [V], nu (n_t,3),
    x_m, y_tilde, y_m, y, q (n_t, 2n) [m, rad], q_dot, theta_atan (diagnostic
    atan(w_{n+1}/L)), nfev, njev, nlu, success, message.
    """
    p = params(p)
    c = _ctrl(ctrl)
    n = int(p["n_elements"])
    L = float(p["L"])
    md = modal(p, m_a0, p_a)
    M, Km, B0, V = md["M"], md["K_m"], md["B0"], md["V"]
    Cdamp = M @ V @ np.diag(2.0 * md["zeta"] * md["omega"]) @ V.T @ M
    e = _estar(n)
    Minv = np.linalg.inv(M)
    loop = _Loop(
        Kd=Minv @ Km,
        Cd=Minv @ Cdamp,
        bu=Minv @ B0,
        f0=Minv @ e * (float(m_a0) / L),
        g=e / L,
        c=c,
    )
    out = _solve(loop, c["nu0"], t_eval, rtol, atol, method)
    N = loop.N
    out["q"] = out["z"][:, :N]
    out["q_dot"] = out["z"][:, N : 2 * N]
    out["theta_atan"] = np.arctan(out["q"][:, 2 * n - 2] / L)
    return out


def closed_loop_modal_numpy(
    p: Mapping[str, Any] | None,
    m_a0: float,
    p_a: float,
    ctrl: Mapping[str, Any] | None,
    t_eval,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    method: str = "Radau",
) -> dict[str, Any]:
    """Closed loop of MODEL §6 in MODAL coordinates (eta, eta_dot, nu_hat, x_m).

    eta'' = -2 zeta omega eta' - omega^2 eta + b1 u + d   (eq 19 with d, MODEL §4),
    theta = c0 . eta.  Same controller and return dict as
    :func:`closed_loop_physical`, with ``eta``/``eta_dot`` instead of ``q``/``q_dot``.
    The state has 4n + 4 entries (24 for n = 5).  RHS and Jacobian are one
    precomputed mat-vec / matrix copy plus O(n) vector work per call: this is the
    scipy baseline for speed benchmarks.
    """
    p = params(p)
    c = _ctrl(ctrl)
    md = modal(p, m_a0, p_a)
    om, ze = md["omega"], md["zeta"]
    loop = _Loop(
        Kd=np.diag(om**2),
        Cd=np.diag(2.0 * ze * om),
        bu=md["b1"],
        f0=md["d"],
        g=md["c0"],
        c=c,
    )
    out = _solve(loop, c["nu0"], t_eval, rtol, atol, method)
    N = loop.N
    out["eta"] = out["z"][:, :N]
    out["eta_dot"] = out["z"][:, N : 2 * N]
    return out


def closed_loop_metrics(
    p: Mapping[str, Any] | None,
    m_a0: float,
    p_a: float,
    ctrl: Mapping[str, Any] | None,
    T: float,
    rtol: float = 1e-8,
    atol: float = 1e-11,
) -> dict[str, float]:
    """ISE and peak voltage of the modal closed loop (MODEL §6) on [0, T], from the DENSE
    solution (``solve_ivp(..., dense_output=True)``, Radau with the analytic Jacobian), never
    from a save grid:

    * ``ise_theta`` = int_0^T (theta - theta_cmd)^2 dt [rad^2 s]: Gauss-Legendre with 6 nodes
      on every accepted step of the interpolant (Radau's is a cubic per step, so the
      integrand is a polynomial of degree 6 there and the rule is exact on it);
    * ``peak_voltage`` = max_t |u(t)| [V]: |u| on 16 points per step, then a bounded scalar
      maximization on the best step and its neighbours.

    Tolerances: the closed loop's state spans nu_hat ~ 1e3 and eta ~ 1e-5; at rtol = 1e-8,
    atol = 1e-11 the ISE agrees with rtol = 1e-10, atol = 1e-12 to ~1e-11 relative.
    Returns dict(ise_theta, peak_voltage, success, nfev).
    """
    loop = _make_loop("modal", p, m_a0, p_a, ctrl)
    c = _ctrl(ctrl)
    th_cmd = math.radians(float(c["theta_cmd_deg"]))
    sol = solve_ivp(loop.rhs, (0.0, float(T)), loop.z0(c["nu0"]), method="Radau", jac=loop.jac, rtol=rtol, atol=atol,
                    dense_output=True)
    ts = sol.t
    x, w = np.polynomial.legendre.leggauss(6)
    mid, half = 0.5 * (ts[1:] + ts[:-1]), 0.5 * (ts[1:] - ts[:-1])
    tq = (mid[:, None] + half[:, None] * x[None, :]).ravel()
    e = loop.outputs(sol.sol(tq))["theta"] - th_cmd
    ise = float(np.sum((half[:, None] * w[None, :]).ravel() * e**2))
    absu = lambda t: float(np.abs(loop.outputs(sol.sol(np.atleast_1d(t)))["u"][0]))
    fr = np.linspace(0.0, 1.0, 16)
    tg = (ts[:-1, None] + (ts[1:] - ts[:-1])[:, None] * fr[None, :]).ravel()
    ug = np.abs(loop.outputs(sol.sol(tg))["u"])
    k = int(np.argmax(ug)) // fr.size
    lo, hi = ts[max(k - 1, 0)], ts[min(k + 2, ts.size - 1)]
    res = scipy.optimize.minimize_scalar(lambda t: -absu(t), bounds=(lo, hi), method="bounded",
                                         options={"xatol": 1e-12 * max(float(T), 1.0)})
    peak = max(float(ug.max()), -float(res.fun), absu(0.0), absu(float(T)))
    return dict(ise_theta=ise, peak_voltage=peak, success=bool(sol.success), nfev=int(sol.nfev))


def static_voltage(p: Mapping[str, Any] | None, m_a0: float, p_a: float, theta_cmd_deg: float) -> float:
    """The voltage [V] that holds the fin at theta_cmd at rest (MODEL §2-3): the static
    balance K_m q = B0 u + e* m_a0 / L with theta = w_{n+1} / L, solved for u (two linear
    solves with the reference FE model)."""
    p = params(p)
    n, L = int(p["n_elements"]), float(p["L"])
    M, K, B0 = fem_matrices(p)
    Km = _aero_stiffness(K, p_a, L)
    e = _estar(n)
    q_u = np.linalg.solve(Km, B0)  # per volt
    q_a = np.linalg.solve(Km, e * (float(m_a0) / L))  # the aerodynamic moment at theta = 0
    return float((math.radians(float(theta_cmd_deg)) * L - e @ q_a) / (e @ q_u))


def _make_loop(kind: str, p, m_a0, p_a, ctrl) -> _Loop:
    """Internal helper (tests): build the RHS/Jacobian object without solving."""
    p = params(p)
    c = _ctrl(ctrl)
    md = modal(p, m_a0, p_a)
    if kind == "modal":
        om, ze = md["omega"], md["zeta"]
        return _Loop(np.diag(om**2), np.diag(2 * ze * om), md["b1"], md["d"], md["c0"], c)
    n, L = int(p["n_elements"]), float(p["L"])
    M, Km, B0, V = md["M"], md["K_m"], md["B0"], md["V"]
    Cdamp = M @ V @ np.diag(2.0 * md["zeta"] * md["omega"]) @ V.T @ M
    e = _estar(n)
    Minv = np.linalg.inv(M)
    return _Loop(Minv @ Km, Minv @ Cdamp, Minv @ B0, Minv @ e * (m_a0 / L), e / L, c)


# ---------------------------------------------------------------------------
# Analytic references
# ---------------------------------------------------------------------------


def cantilever_frequency_equation(lam, mass_ratio: float = 0.0, inertia_ratio: float = 0.0):
    """Clamped-free Euler-Bernoulli frequency function, scaled by 1/cosh(lam).

    lam = beta L with beta^4 = rhoA omega^2 / EI.  With a tip point mass m_t and a
    tip rotary inertia J_t, mass_ratio Mr = m_t/(rhoA L), inertia_ratio
    Jr = J_t/(rhoA L^3).

    Derivation: W(x) = A (cosh bx - cos bx) + B (sinh bx - sin bx) satisfies the
    clamp W(0) = W'(0) = 0.  Hamilton's principle with the tip kinetic energy
    1/2 m_t w_t(L)^2 + 1/2 J_t w_xt(L)^2 gives the natural boundary conditions
        EI W''(L)  = +J_t omega^2 W'(L)      (moment balances rotary inertia)
        EI W'''(L) = -m_t omega^2 W(L)       (shear balances translational inertia)
    Setting the 2x2 determinant for (A, B) to zero and simplifying with
    cosh^2 - sinh^2 = 1, cos^2 + sin^2 = 1 gives (cf. Blevins, "Formulas for
    Natural Frequency and Mode Shape", cantilever with tip mass and inertia;
    Laura, Pombo & Susemihl, J. Sound Vib. 37 (1974) 161):

        1 + cos l cosh l
          + l Mr (cos l sinh l - sin l cosh l)
          - l^3 Jr (sin l cosh l + cos l sinh l)
          + l^4 Mr Jr (1 - cos l cosh l) = 0.

    Mr = Jr = 0 is the classic 1 + cos l cosh l = 0.  The function returned is
    the left-hand side divided by cosh l (same roots, no overflow).
    """
    l = np.asarray(lam, dtype=float)
    ch = np.cosh(l)
    sech = 1.0 / ch
    th = np.tanh(l)
    co, si = np.cos(l), np.sin(l)
    Mr, Jr = float(mass_ratio), float(inertia_ratio)
    return (
        sech
        + co
        + l * Mr * (co * th - si)
        - l**3 * Jr * (si + co * th)
        + l**4 * Mr * Jr * (sech - co)
    )


def _cantilever_det(lam, Mr, Jr):
    """Direct 2x2 determinant of the tip BCs (cross-check; equals 2 cosh(l) x the
    scaled frequency function)."""
    l = float(lam)
    ch, sh, co, si = math.cosh(l), math.sinh(l), math.cos(l), math.sin(l)
    # W = A a(x) + B b(x); derivatives in units of beta^k, at x = L (lam = bL)
    a0, a1, a2, a3 = ch - co, sh + si, ch + co, sh - si
    b0, b1, b2, b3 = sh - si, ch - co, sh + si, ch + co
    # EI b^2 W'' - J w^2 b W' = 0  ->  W'' - Jr l^3 W'/... in lam units:
    #   rows scaled: W''(L)/b^2 - Jr l^3 W'(L)/b = 0 ; W'''(L)/b^3 + Mr l W(L) = 0
    r1 = (a2 - Jr * l**3 * a1, b2 - Jr * l**3 * b1)
    r2 = (a3 + Mr * l * a0, b3 + Mr * l * b0)
    return r1[0] * r2[1] - r1[1] * r2[0]


def cantilever_frequencies_analytic(
    EI: float,
    rhoA: float,
    L: float,
    n_modes: int,
    tip_inertia_J: float = 0.0,
    tip_mass: float = 0.0,
) -> np.ndarray:
    """First ``n_modes`` natural frequencies [rad/s] of a clamped-free E-B beam.

    EI [N m^2], rhoA [kg/m], L [m]; optional tip ROTARY inertia J_t [kg m^2] and
    tip point mass m_t [kg].  Roots lam_k of :func:`cantilever_frequency_equation`
    are bracketed by sign changes on a fine grid and refined with
    ``scipy.optimize.brentq``; omega_k = lam_k^2 sqrt(EI/(rhoA L^4)).

    NOTE: jaxfin (and :func:`fem_matrices`) add J_f/L^2 as a *translational* mass at
    w_{n+1} (eq 9), so the analytic equivalent of the FE model with fin inertia J_f
    is ``tip_mass = J_f / L**2``, ``tip_inertia_J = 0``.
    """
    Mr = float(tip_mass) / (rhoA * L)
    Jr = float(tip_inertia_J) / (rhoA * L**3)
    f = lambda x: float(cantilever_frequency_equation(x, Mr, Jr))  # noqa: E731
    roots: list[float] = []
    step = 0.01
    lo = 1e-6
    flo = f(lo)
    while len(roots) < n_modes:
        hi = lo + step
        fhi = f(hi)
        if flo == 0.0:
            roots.append(lo)
        elif flo * fhi < 0.0:
            roots.append(scipy.optimize.brentq(f, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps))
        lo, flo = hi, fhi
        if lo > 1e4:
            raise RuntimeError("root bracketing failed")
    lam = np.array(roots[:n_modes])
    return lam**2 * math.sqrt(EI / (rhoA * L**4))


def static_tip_deflection_moment(M: float, EI: float, L: float) -> float:
    """Tip deflection [m] of a cantilever under a tip moment M [N m]: M L^2 / (2 EI)."""
    return M * L**2 / (2.0 * EI)


def static_tip_slope_moment(M: float, EI: float, L: float) -> float:
    """Tip slope [rad] of a cantilever under a tip moment M [N m]: M L / EI."""
    return M * L / EI
