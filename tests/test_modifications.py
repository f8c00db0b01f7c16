"""Beyond the paper: robust adaptive-law modifications, saturation + anti-windup, amplifier lag,
command schedules, maneuvers α(t), measurement noise and delay (issue 6).

Each modified law is checked against an independent scipy `solve_ivp` (Radau) of the same
equations, written out here from the docstrings in `jaxfin/_control.py` / `_closed_loop.py`
(it imports only `tests/reference.py` for the FE / modal matrices). To keep the suite fast the
plants are low order (n_elements = 1 or 2) and the horizons short; the physics is the same.
"""

import dataclasses
import math
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jaxfin
from jaxfin._closed_loop import Maneuver
from jaxfin._control import Measurement, piecewise_linear
from jaxfin._io import scenario_from_dict, scenario_to_dict
from jaxfin._metrics import compute_metrics

from . import reference as R


# ----------------------------------------------------------------------------------------
# The independent model
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class Opts:
    """The modified law, written out independently (see CGTController's docstring)."""

    mu: float = 0.5
    Gamma: float = 5e6
    nu0: tuple = (-10.0, 0.0, 0.0)
    A_m: float = -6.0
    B_m: float = 6.0
    mod: str = "none"
    sigma: float = 0.0
    proj: str = "none"
    center: tuple = (0.0, 0.0, 0.0)
    radius: tuple = (1e6, 1e6, 1e6)
    eps: float = 0.1
    u_max: float = math.inf
    aw: bool = False
    k_aw: float = 4.4e-4
    tau_a: float = 0.0
    cmd: tuple = ((0.0, math.radians(10.0)),)
    noise: tuple = (0.0, 0.0)
    seed: int = 0
    noise_dt: float = 1e-3
    horizon: float = 1.0
    delay: float = 0.0


def _proj_np(o: Opts, nu, v):
    if o.proj == "none":
        return v
    c, r, e = np.array(o.center), np.array(o.radius), o.eps
    if o.proj == "box":
        out = v.copy()
        for i in range(3):
            s = ((nu[i] - c[i]) / r[i]) ** 2
            f = ((1 + e) * s - 1) / e
            if f > 0 and (nu[i] - c[i]) * v[i] > 0:
                out[i] = v[i] * (1 - f)
        return out
    s = np.sum(((nu - c) / r) ** 2)
    f = ((1 + e) * s - 1) / e
    g = 2 * (1 + e) / e * (nu - c) / r**2
    G = o.Gamma * np.eye(3)  # scalar Γ in these tests
    if f > 0 and g @ v > 0:
        return v - f * (G @ g) * (g @ v) / (g @ G @ g)
    return v


def scipy_modal(md, o: Opts, t_eval, *, maneuver=None, physical=None, rtol=1e-10, atol=1e-12):
    """Plant in modal coordinates (or physical, `physical=(M, K, B0, e, L, Cdamp)` with a
    time-varying K(α(t))) + the modified controller. Returns dict of signals."""
    om, ze, b1, c0, d = md["omega"], md["zeta"], md["b1"], md["c0"], md["d"]
    if physical is None:
        N = om.size
    else:
        Mp, Kp, B0, e, L, Cd = physical
        N = Mp.shape[0]
        Minv = np.linalg.inv(Mp)
    ct = np.array([p[0] for p in o.cmd])
    cv = np.array([p[1] for p in o.cmd])
    n_k = int(math.ceil(o.horizon / o.noise_dt)) + 1
    unit = np.random.default_rng(o.seed).standard_normal((n_k, 2))
    grid = np.arange(n_k) * o.noise_dt
    nz = 4 + (1 if o.aw else 0) + (1 if o.tau_a > 0 else 0) + (2 if o.delay > 0 else 0)
    i_aw = 4
    i_amp = 4 + (1 if o.aw else 0)
    i_w = i_amp + (1 if o.tau_a > 0 else 0)

    def ctrl(t, th, thd, z):
        dz = np.zeros(nz)
        if o.delay > 0:
            w = z[i_w : i_w + 2]
            x = np.array([th, thd])
            dz[i_w : i_w + 2] = (x - w) / (o.delay / 2)
            th, thd = 2 * w - x
        th = th + o.noise[0] * np.interp(t, grid, unit[:, 0])
        thd = thd + o.noise[1] * np.interp(t, grid, unit[:, 1])
        nu, xm = z[:3], z[3]
        cmd = np.interp(t, ct, cv) if ct.size > 1 else cv[0]
        um = o.mu * cmd
        yt = xm - (thd + o.mu * th)
        phi = np.array([yt, xm, um])
        ucmd = nu @ phi
        usat = min(max(ucmd, -o.u_max), o.u_max)
        eps = yt
        if o.aw:
            dz[i_aw] = o.A_m * z[i_aw] + o.k_aw * (usat - ucmd)
            eps = yt + z[i_aw]
        u = usat
        if o.tau_a > 0:
            u = z[i_amp]
            dz[i_amp] = (usat - u) / o.tau_a
        leak = {"none": 0.0, "sigma": o.sigma * nu, "e": o.sigma * abs(eps) * nu}[o.mod]
        dz[:3] = _proj_np(o, nu, o.Gamma * (phi * eps - leak))
        dz[3] = o.A_m * xm + o.B_m * um
        return u, ucmd, dz

    def rhs(t, s):
        q, qd, z = s[:N], s[N : 2 * N], s[2 * N :]
        if physical is None:
            th, thd = c0 @ q, c0 @ qd
        else:
            th, thd = e @ q / L, e @ qd / L
        u, _, dz = ctrl(t, th, thd, z)
        if physical is None:
            acc = -2 * ze * om * qd - om**2 * q + b1 * u + d
            if maneuver is not None:
                m_now, p_now = R.aero_default(np.interp(t, *maneuver[:2]))
                m_nom, p_nom = R.aero_default(maneuver[2])
                acc = acc + c0 * ((m_now - m_nom) + (p_now - p_nom) * th)
        else:
            m_now, p_now = R.aero_default(np.interp(t, *maneuver[:2]))
            Km = Kp - (p_now / L**2) * np.outer(e, e)
            acc = Minv @ (B0 * u + e / L * m_now - Cd @ qd - Km @ q)
        return np.concatenate([qd, acc, dz])

    s0 = np.zeros(2 * N + nz)
    s0[2 * N : 2 * N + 3] = o.nu0
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), s0, method="Radau", t_eval=t_eval, rtol=rtol, atol=atol)
    assert sol.success, sol.message
    S = sol.y.T
    out = dict(nu=S[:, 2 * N : 2 * N + 3], u=[], u_cmd=[], theta=[])
    for t, s in zip(sol.t, S):
        q, qd, z = s[:N], s[N : 2 * N], s[2 * N :]
        if physical is None:
            th, thd = c0 @ q, c0 @ qd
        else:
            th, thd = e @ q / L, e @ qd / L
        u, ucmd, _ = ctrl(t, th, thd, z)
        out["u"].append(u)
        out["u_cmd"].append(ucmd)
        out["theta"].append(th)
    return {k: np.asarray(v) for k, v in out.items()}


def _scenario(n_elements, controller, T, n_save, *, maneuver=None, rtol=1e-8, atol=1e-10, max_steps=100_000):
    # Tight tolerances: the Kvaerno5 path (the structured Rosenbrock solver's fixed step
    # buffer is sized for its default tolerances; it is checked on these options in
    # test_default_solver_handles_all_options below).
    beam = jaxfin.Beam(n_elements=n_elements)
    return jaxfin.Scenario(
        beam=beam,
        controller=controller,
        options=jaxfin.SimulationOptions(
            T=T, n_save=n_save, rtol=rtol, atol=atol, max_steps=max_steps, solver=jaxfin.DiffraxSolver()
        ),
        maneuver=maneuver,
    )


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(np.asarray(b))), 1e-300))


# ----------------------------------------------------------------------------------------
# Shared solves (module scope: each distinct static configuration compiles once)
# ----------------------------------------------------------------------------------------

T1 = 0.5
SCHED = ((0.0, 0.0), (0.1, math.radians(8.0)), (0.3, math.radians(8.0)), (0.3, math.radians(4.0)), (0.5, math.radians(4.0)))
KS = Opts(
    Gamma=1e5, mod="sigma", sigma=1e-6, proj="ellipsoid", radius=(150.0, 3000.0, 3000.0), u_max=20.0, aw=True,
    tau_a=1e-4, cmd=SCHED, noise=(2e-6, 1e-5), seed=7, noise_dt=5e-3, horizon=T1, delay=1e-4,
)  # fmt: skip


@pytest.fixture(scope="module")
def kitchen_sink():
    """σ-mod + ellipsoid projection + saturation + anti-windup + amplifier lag + schedule +
    noise + delay, all at once, n_elements = 2, against scipy."""
    o = KS
    ctrl = jaxfin.CGTController(
        Gamma=o.Gamma, modification="sigma", sigma=o.sigma, projection="ellipsoid", proj_radius=o.radius, u_max=o.u_max,
        anti_windup="augmented", amp_lag=True, amp_tau=o.tau_a,
        cmd_times=[p[0] for p in SCHED], cmd_values=[p[1] for p in SCHED],
        measurement=Measurement(noise_theta=o.noise[0], noise_theta_dot=o.noise[1], seed=o.seed, dt=o.noise_dt, horizon=T1, delay=o.delay),
    )  # fmt: skip
    sc = _scenario(2, ctrl, T1, 201)
    sol = jaxfin.simulate(sc)
    md = R.modal(R.params(n_elements=2), float(sc.aero.m_a0), float(sc.aero.p_a))
    ref = scipy_modal(md, o, np.asarray(sol.t), rtol=1e-8, atol=1e-11)
    return sc, sol, ref


MAN = ((0.0, 0.1, 0.4, 0.5), (-10.0, -10.0, 6.0, 6.0), -10.0)
EB = Opts(Gamma=1e5, mod="e", sigma=1e-4, proj="box", center=(0.0, 0.0, 0.0), radius=(100.0, 60.0, 3000.0), u_max=20.0,
          cmd=((0.0, math.radians(10.0)),), horizon=T1)  # fmt: skip


@pytest.fixture(scope="module")
def maneuver_run():
    """e-mod + box projection + saturation on a maneuver α: −10° → +6°, n_elements = 2,
    against scipy in PHYSICAL coordinates with K_m(α(t)) (not the modal-basis form)."""
    o = EB
    ctrl = jaxfin.CGTController(Gamma=o.Gamma, modification="e", sigma=o.sigma, projection="box", proj_radius=o.radius, u_max=o.u_max)
    man = Maneuver(times=MAN[0], alpha_deg=MAN[1])  # about the scenario's α₀ = MAN[2] (the default)
    sc = _scenario(2, ctrl, T1, 201, maneuver=man)
    sol = jaxfin.simulate(sc)
    p = R.params(n_elements=2)
    m_nom, p_nom = R.aero_default(MAN[2])
    md = R.modal(p, m_nom, p_nom)
    M, K, B0 = R.fem_matrices(p)
    e = R._estar(2)
    L = p["L"]
    V = md["V"]
    Cd = M @ V @ np.diag(2 * md["zeta"] * md["omega"]) @ V.T @ M
    ref = scipy_modal(md, o, np.asarray(sol.t), maneuver=MAN, physical=(M, K, B0, e, L, Cd), rtol=1e-8, atol=1e-13)
    return sc, sol, ref


# ----------------------------------------------------------------------------------------
# Against scipy
# ----------------------------------------------------------------------------------------


def test_kitchen_sink_matches_scipy(kitchen_sink):
    sc, sol, ref = kitchen_sink
    assert bool(sol.ok)
    assert sc.controller.n_state == 4 + 1 + 1 + 2
    e_th, e_u, e_nu = _rel(sol.theta, ref["theta"]), _rel(sol.u, ref["u"]), _rel(sol.nu, ref["nu"])
    print(f"kitchen sink: rel err theta {e_th:.2e}, u {e_u:.2e}, nu {e_nu:.2e}")
    assert e_th < 1e-4 and e_u < 1e-3 and e_nu < 1e-4
    # the options really were exercised
    assert float(compute_metrics(sol).time_saturated) > 0.01
    assert np.max(np.abs(np.asarray(sol.u_cmd))) > 1.2 * KS.u_max


def test_maneuver_emod_box_matches_physical_scipy(maneuver_run):
    sc, sol, ref = maneuver_run
    assert bool(sol.ok)
    e_th, e_u, e_nu = _rel(sol.theta, ref["theta"]), _rel(sol.u, ref["u"]), _rel(sol.nu, ref["nu"])
    print(f"maneuver/e-mod/box: rel err theta {e_th:.2e}, u {e_u:.2e}, nu {e_nu:.2e}")
    assert e_th < 1e-4 and e_u < 1e-3 and e_nu < 1e-4
    np.testing.assert_allclose(sol.alpha_deg, np.interp(np.asarray(sol.t), MAN[0], MAN[1]), atol=1e-12)


def test_saturation_is_never_exceeded(kitchen_sink, maneuver_run):
    for (sc, sol, _), u_max in ((kitchen_sink, KS.u_max), (maneuver_run, EB.u_max)):
        assert np.max(np.abs(np.asarray(sol.u))) <= u_max * (1 + 1e-12)
        assert np.max(np.abs(np.asarray(sol.u_cmd))) > u_max  # it was active


def test_time_saturated_metric(maneuver_run):
    _, sol, _ = maneuver_run
    t, sat = np.asarray(sol.t), (np.abs(np.asarray(sol.u_cmd)) >= EB.u_max).astype(float)
    expect = np.sum(0.5 * (sat[1:] + sat[:-1]) * np.diff(t))
    assert float(compute_metrics(sol).time_saturated) == pytest.approx(expect, rel=1e-12)
    assert expect > 0.05
    paper_like = dataclasses.replace(sol, u_max=jnp.asarray(math.inf))
    assert float(compute_metrics(paper_like).time_saturated) == 0.0


def test_projection_keeps_nu_in_its_set(kitchen_sink, maneuver_run):
    _, sol, _ = kitchen_sink
    s = np.sum((np.asarray(sol.nu) / np.array(KS.radius)) ** 2, axis=1)
    print(f"ellipsoid: max s = {s.max():.6f}")
    assert s.max() <= 1.0 + 1e-6 and s.max() > 1.0 / (1.0 + KS.eps)  # reached the boundary layer
    _, sol, _ = maneuver_run
    r = np.max(np.abs(np.asarray(sol.nu)) / np.array(EB.radius), axis=0)
    print(f"box: max |nu_i|/r_i = {r}")
    assert np.all(r <= 1.0 + 1e-6) and np.any(r > 1.0 / math.sqrt(1.0 + EB.eps))


# ----------------------------------------------------------------------------------------
# Boundedness under a persistent disturbance (the reason the modifications exist)
# ----------------------------------------------------------------------------------------


def test_sigma_and_e_modification_keep_nu_bounded_where_plain_law_drifts():
    """Simplified setting: n_elements = 1, Γ = 1e3·I, T = 20 s, θ_cmd = 2°, and a persistent
    disturbance, measurement noise on θ̇ (σ_n = 0.02 rad/s). The plain law has ν̂̇₁ = Γ ỹ² ≥ 0:
    the output-feedback gain ν̂₁ drifts up without bound (∝ t), whereas the σ-law settles at
    ν̂₁ ≈ E[ỹ²]/σ and the e-law stays below a level ~ E|ỹ|/σ. The σ = 0 and σ > 0 runs share
    one compiled, vmapped solve."""
    T = 20.0
    meas = Measurement(noise_theta_dot=0.02, seed=3, dt=1e-2, horizon=T)
    base = dict(Gamma=1e3, theta_cmd=math.radians(2.0), measurement=meas)

    def run(ctrl):
        return jaxfin.simulate(_scenario(1, ctrl, T, 81, rtol=1e-5, atol=1e-7, max_steps=400_000))

    sig = jax.vmap(lambda s: run(jaxfin.CGTController(modification="sigma", sigma=s, **base)))(jnp.array([0.0, 5e-4]))
    emod = run(jaxfin.CGTController(modification="e", sigma=0.025, **base))
    print("results:", sig.result, emod.result, sig.num_steps, emod.num_steps)
    assert bool(jnp.all(sig.ok)) and bool(emod.ok)
    plain, smod, e_nu = np.asarray(sig.nu[0, :, 0]), np.asarray(sig.nu[1, :, 0]), np.asarray(emod.nu[:, 0])
    h = plain.size // 2
    print(f"nu1(T/2), nu1(T): plain {plain[h]:.1f} {plain[-1]:.1f}; sigma {smod[h]:.1f} {smod[-1]:.1f}; e {e_nu[h]:.1f} {e_nu[-1]:.1f}")
    # plain drifts: ν̂₁ never decreases (ν̂̇₁ = Γỹ² ≥ 0) and still grows in the second half
    assert np.all(np.diff(plain) >= -1e-9) and plain[-1] - plain[h] > 3.0
    # modified laws: bounded and nearly flat in the second half, far below the drift
    for nu in (smod, e_nu):
        assert abs(nu[-1] - nu[h]) < 0.1 * (plain[-1] - plain[h])
        assert nu[-1] < 0.2 * plain[-1]


# ----------------------------------------------------------------------------------------
# Cheap unit checks: paper law unchanged, schedules, noise, validation, TOML, vmap/grad
# ----------------------------------------------------------------------------------------


def test_defaults_are_the_paper_law_exactly():
    c = jaxfin.CGTController()
    assert c.n_state == 4
    rng = np.random.default_rng(0)
    for _ in range(5):
        th, thd = rng.normal(0, 0.1, 2)
        z = np.array([-10.0, 300.0, 900.0, 0.05]) * rng.uniform(0.5, 2, 4)
        s = c(0.3, th, thd, jnp.asarray(z))
        yt = z[3] - (thd + 0.5 * th)
        phi = np.array([yt, z[3], 0.5 * math.radians(10)])
        np.testing.assert_allclose(s.u, z[:3] @ phi, rtol=1e-14)
        np.testing.assert_allclose(s.u_cmd, s.u, rtol=0)
        np.testing.assert_allclose(s.z_dot[:3], 5e6 * phi * yt, rtol=1e-13)
        np.testing.assert_allclose(s.z_dot[3], -6 * z[3] + 6 * phi[2], rtol=1e-14)


def test_piecewise_linear_schedule_with_ramps_and_steps():
    times = jnp.array([0.0, 1.0, 1.0, 3.0, 4.0])
    vals = jnp.array([0.0, 2.0, -1.0, -1.0, 5.0])
    f = jax.jit(jax.vmap(lambda t: piecewise_linear(t, times, vals)))
    ts = jnp.array([-1.0, 0.0, 0.5, 0.999, 1.0, 1.5, 3.0, 3.5, 4.0, 9.0])
    want = [0.0, 0.0, 1.0, 1.998, -1.0, -1.0, -1.0, 2.0, 5.0, 5.0]
    np.testing.assert_allclose(f(ts), want, atol=1e-12)
    c = jaxfin.CGTController(cmd_times=[0.0, 2.0], cmd_values=[0.0, 0.2])
    assert float(c.command(1.0)) == pytest.approx(0.1)
    assert float(jaxfin.CGTController().command(5.0)) == pytest.approx(math.radians(10))
    g = jax.grad(lambda v: piecewise_linear(0.5, times, v))(vals)
    np.testing.assert_allclose(g, [0.5, 0.5, 0, 0, 0], atol=1e-15)


def test_noise_is_reproducible_from_the_seed_and_interpolated():
    a = Measurement(noise_theta=1e-3, noise_theta_dot=2e-3, seed=11, dt=1e-2, horizon=1.0)
    b = Measurement(noise_theta=1e-3, noise_theta_dot=2e-3, seed=11, dt=1e-2, horizon=1.0)
    c = Measurement(noise_theta=1e-3, noise_theta_dot=2e-3, seed=12, dt=1e-2, horizon=1.0)
    ts = jnp.linspace(0, 1.2, 37)
    na = jax.vmap(a.noise)(ts)
    np.testing.assert_array_equal(na[0], jax.vmap(b.noise)(ts)[0])
    assert not np.allclose(na[0], jax.vmap(c.noise)(ts)[0])
    unit = np.random.default_rng(11).standard_normal((101, 2))
    grid = np.arange(101) * 1e-2
    np.testing.assert_allclose(na[0], 1e-3 * np.interp(ts, grid, unit[:, 0]), rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(na[1], 2e-3 * np.interp(ts, grid, unit[:, 1]), rtol=1e-12, atol=1e-18)
    # the statistics are what was asked for
    big = Measurement(noise_theta=0.5, seed=1, dt=1e-3, horizon=100.0)
    assert np.std(np.asarray(big.unit_noise[:, 0]) * 0.5) == pytest.approx(0.5, rel=0.02)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(modification="leaky"), "controller.modification"),
        (dict(sigma=-1.0), "controller.sigma"),
        (dict(projection="sphere"), "controller.projection"),
        (dict(projection="box", proj_radius=[1.0, -2.0, 3.0]), "controller.proj_radius"),
        (dict(proj_eps=0.0), "controller.proj_eps"),
        (dict(projection="ellipsoid", proj_radius=5.0), "controller.nu0 .* outside the projection set"),
        (dict(projection="box", Gamma=[[1.0, 0.1, 0], [0.1, 1.0, 0], [0, 0, 1.0]]), "must be diagonal"),
        (dict(u_max=0.0), "controller.u_max"),
        (dict(u_max=-5.0), "controller.u_max"),
        (dict(anti_windup="yes"), "controller.anti_windup"),
        (dict(aw_gain=-1.0), "controller.aw_gain"),
        (dict(amp_lag=True, amp_tau=0.0), "controller.amp_tau"),
        (dict(cmd_times=[0.0, 1.0], cmd_values=[0.1]), "controller.cmd_values"),
        (dict(cmd_times=[1.0, 0.0], cmd_values=[0.1, 0.2]), "non-decreasing"),
    ],
)
def test_invalid_parameters_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        jaxfin.CGTController(**kw)


@pytest.mark.parametrize(
    "kw, match",
    [
        # The core names the field path; a scenario file's message names its key (below).
        (dict(noise_theta=-1.0), "controller.measurement.noise_theta"),
        (dict(noise_theta_dot=math.nan), "controller.measurement.noise_theta_dot"),
        (dict(delay=-1e-3), "controller.measurement.delay"),
        (dict(seed=-1), "controller.measurement.seed"),
        (dict(dt=0.0), "controller.measurement.dt"),
    ],
)
def test_invalid_measurement_is_named(kw, match):
    with pytest.raises(ValueError, match=match):
        Measurement(**kw)


def test_invalid_maneuver_is_named():
    with pytest.raises(ValueError, match="maneuver: times must be non-decreasing"):
        Maneuver(times=[0.0, 2.0, 1.0], alpha_deg=[0.0, 1.0, 2.0])


@pytest.mark.parametrize(
    "table, path, toml",
    [
        ({"measurement": {"noise_seed": -1}}, "controller.measurement.seed", r"measurement\.noise_seed = -1"),
        ({"measurement": {"noise_dt": 0.0}}, "controller.measurement.dt", r"measurement\.noise_dt = 0"),
        ({"command": {"A_m": 2.0}}, "controller.ref.A_m", r"command\.A_m = 2"),
        ({"aero": {"alpha_schedule_deg": [[1.0, 0.0], [0.0, 1.0]]}}, "maneuver", r"aero\.alpha_schedule_deg: times"),
        ({"simulation": {"max_steps": 0}}, "options.max_steps", r"simulation\.max_steps = 0"),
    ],
)
def test_file_messages_name_the_file_key(table, path, toml):
    """The core names the field path; reading a file, `_io` rewrites it as the file's key
    (from the registry) and names the file."""
    with pytest.raises(ValueError) as e:
        scenario_from_dict(table, source="case.toml")
    msg = str(e.value)
    assert re.search(toml, msg) and msg.endswith("(in case.toml)") and path not in msg, msg


FULL = {
    "beam": {"n_elements": 2},
    "aero": {"alpha_deg": -10.0, "alpha_schedule_deg": [[0, -10], [2, 5], [4, 5]]},
    "controller": {
        "modification": "e", "sigma": 1e-4, "projection": "ellipsoid", "proj_center": [0, 0, 0],
        "proj_radius": [1e3, 2e4, 2e4], "proj_eps": 0.2, "u_max": 500.0, "anti_windup": "augmented",
        "aw_gain": 3e-4, "amp_tau": 1e-3,
    },
    "command": {"schedule_deg": [[0, 0], [0, 5], [3, 5], [4, -5]]},
    "measurement": {"noise_theta": 1e-5, "noise_theta_dot": 1e-4, "noise_seed": 4, "noise_dt": 2e-3, "delay": 5e-4},
    "simulation": {"T": 4.0},
}  # fmt: skip


def test_toml_keys_build_and_round_trip():
    sc, _ = scenario_from_dict(FULL)
    c = sc.controller
    assert (c.modification, c.projection, c.anti_windup, c.amp_lag) == ("e", "ellipsoid", "augmented", True)
    # The delay's Padé order is chosen from the plant's highest mode (ω_max·τ ≈ 2.1 rad here, where
    # order 1 is tens of degrees short): 2 states per order, one set per measured channel (θ, θ̇).
    assert c.measurement.delay_states and c.measurement.horizon == 4.0 and c.measurement.pade_order >= 2
    assert c.n_state == 6 + 2 * c.measurement.pade_order
    assert float(c.command(2.0)) == pytest.approx(math.radians(5.0))
    assert float(sc.maneuver.alpha(1.0)) == pytest.approx(-2.5)
    back, _ = scenario_from_dict(scenario_to_dict(sc))
    assert jax.tree.structure(back) == jax.tree.structure(sc)
    arrays = lambda x: jax.tree.leaves(eqx.filter(x, eqx.is_array))  # noqa: E731
    for a, b in zip(arrays(back), arrays(sc)):
        np.testing.assert_allclose(a, b, rtol=1e-12)
    # defaults stay the paper: no new tables appear
    d = scenario_to_dict(scenario_from_dict({})[0])
    assert "measurement" not in d and "schedule_deg" not in d["command"] and "alpha_schedule_deg" not in d["aero"]


@pytest.mark.parametrize(
    "patch, match",
    [
        ({"controller": {"modification": "sig"}}, "controller.modification"),
        ({"command": {"schedule_deg": [[0, 1, 2]]}}, r"command.schedule_deg\[0\]"),
        ({"aero": {"alpha_schedule_deg": []}}, "aero.alpha_schedule_deg"),
        ({"controller": {"amp_tau": -1.0}}, "controller.amp_tau"),
        ({"measurement": {"noise_sed": 1}}, "did you mean 'noise_seed'"),
    ],
)
def test_toml_errors_name_the_key(patch, match):
    with pytest.raises((ValueError, TypeError), match=match):
        scenario_from_dict(patch)


def test_controller_options_vmap_and_grad():
    """Continuous parameters of every option are traceable: vmap over σ, u_max, τ_a, delay and
    noise level, and gradients exist (a controller evaluation; the full-solve gradient goes
    through the same code)."""
    z = jnp.array([5.0, 2000.0, 2000.0, 0.05, 0.01, 100.0, 0.01, 0.2])

    def u_of(p):
        c = jaxfin.CGTController(
            modification="sigma", sigma=p[0], projection="ellipsoid", proj_radius=3e3, u_max=p[1],
            anti_windup="augmented", amp_lag=True, amp_tau=p[2],
            measurement=Measurement(noise_theta_dot=p[3], delay=p[4], delay_states=True, horizon=1.0),
        )  # fmt: skip
        s = c(0.37, 0.02, 0.3, z)  # (θ, θ̇) ≠ the delay states w = (0.01, 0.2): τ matters
        return s.u_cmd + jnp.sum(s.z_dot)

    P = jnp.array([[1e-6, 50.0, 1e-3, 1e-3, 1e-3], [2e-6, 80.0, 2e-3, 0.0, 0.0]])
    batched = jax.vmap(u_of)(P)
    np.testing.assert_allclose(batched, [u_of(p) for p in P], rtol=1e-12)
    # Every partial derivative against a central difference (relative step 1e-6; u_of is
    # smooth here: u_cmd ≈ 274 V is saturated at u_max = 50 V, away from the clip's kink).
    g = np.asarray(jax.grad(u_of)(P[0]))
    f = jax.jit(u_of)
    for k in range(P.shape[1]):
        h = 1e-6 * float(P[0, k])
        fd = (float(f(P[0].at[k].add(h))) - float(f(P[0].at[k].add(-h)))) / (2 * h)
        assert g[k] == pytest.approx(fd, rel=1e-6), (k, g[k], fd)
    assert np.all(g != 0)  # each option's parameter reaches the output (no silently dead path)


@pytest.mark.parametrize("run", ["kitchen_sink", "maneuver_run"])
def test_default_solver_handles_all_options(run, request):
    """The structured Rosenbrock solver (the default) on the same modified laws, at its
    default tolerances, against the independent scipy solves above."""
    sc, _, ref = request.getfixturevalue(run)
    fast = eqx.tree_at(lambda s: s.options, sc, jaxfin.SimulationOptions(T=sc.options.T, n_save=sc.options.n_save))
    assert isinstance(fast.options.solver, jaxfin.RosenbrockSolver)
    sol = jaxfin.simulate(fast)
    assert bool(sol.ok)
    assert _rel(sol.theta, ref["theta"]) < 1e-4
    assert _rel(sol.u, ref["u"]) < 1e-3
