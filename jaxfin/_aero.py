"""Aerodynamic hinge moment m_a = m_a0(α) + p_a(α)·θ (paper eq 14, docs/model.md §3)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._params import check_fields
from ._validate import as_float

# The two CFD points of the paper (Section IV): (α [deg], m_a0 [N·m], p_a [N·m/rad]).
CFD_POINTS = ((-10.0, -0.005, 0.0263), (10.0, 0.005, -0.0286))


def _line_through_cfd_points(col: int) -> tuple[float, float]:
    (a1, *v1), (a2, *v2) = CFD_POINTS
    slope = (v2[col] - v1[col]) / (a2 - a1)
    return (v1[col] - slope * a1, slope)


class AeroPoint(eqx.Module):
    """Aerodynamic coefficients at one angle of attack.

    **Fields:**
    - `m_a0`: moment at zero fin angle [N·m].
    - `p_a`: moment slope with respect to the fin angle θ [N·m/rad].
    """

    m_a0: Float[Array, ""] = eqx.field(converter=as_float)
    p_a: Float[Array, ""] = eqx.field(converter=as_float)

    def __check_init__(self):
        check_fields(self, "aero")


class AeroPolynomial(eqx.Module):
    """m_a0(α) and p_a(α) as polynomials in α [deg] (eq 14).

    Coefficients are in increasing powers: p_a(α) = Σ_k p_coeffs[k]·α^k. The default is the
    straight line through the paper's two CFD points, p_a = −0.001150 − 0.002745·α and
    m_a0 = 0.0005·α.

    **Fields:**
    - `p_coeffs`: coefficients of p_a [N·m/rad/deg^k].
    - `m_coeffs`: coefficients of m_a0 [N·m/deg^k].
    """

    p_coeffs: Float[Array, " k"] = eqx.field(default=_line_through_cfd_points(1), converter=as_float)
    m_coeffs: Float[Array, " k"] = eqx.field(default=_line_through_cfd_points(0), converter=as_float)

    def __check_init__(self):
        for name in ("p_coeffs", "m_coeffs"):
            value = getattr(self, name)
            if value.ndim != 1 or value.shape[0] < 1:
                raise ValueError(f"aero_poly.{name} has shape {value.shape}: must be a non-empty list of coefficients")
        check_fields(self, "aero_poly")

    def __call__(self, alpha_deg) -> AeroPoint:
        alpha = jnp.asarray(alpha_deg, dtype=jnp.float64)
        powers = lambda c: jnp.sum(c * alpha[..., None] ** jnp.arange(c.shape[0]), axis=-1)
        return AeroPoint(m_a0=powers(self.m_coeffs), p_a=powers(self.p_coeffs))
