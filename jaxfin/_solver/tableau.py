"""Rosenbrock tableaus in the transformed form of Hairer & Wanner (*Solving ODEs II*, §IV.7,
eq (7.25)), the form `batch.step` evaluates:

    (1/(γh) I − J) k_i = f(t + c_i h, y + Σ_j a_ij k_j) + (1/h) Σ_j c_ij k_j + h d_i f_t,
    y₁ = y + Σ_i m_i k_i,   err = Σ_i e_i k_i   (the order-p minus the embedded solution),

with one Jacobian J = ∂f/∂y and f_t = ∂f/∂t per step. A dense output is
y(s) = (1 − s) y₀ + s (y₁ + (1 − s)(Σ_j d2_j k_j + s Σ_j d3_j k_j)), s ∈ [0, 1].

Stages whose evaluation point equals the previous stage's (same a_i· and c_i) reuse its
f (no new evaluation): `evaluations` counts the distinct ones.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class RosenbrockTableau:
    """One Rosenbrock method (static: plain tuples of floats).

    **Fields:** `name`; `order` p (the error estimate is of order p − 1, so the step-size
    controller uses exponent 1/p); `gamma` γ; `c` stage times; `d` the f_t coefficients;
    `a`, `cc` the strictly lower transformed coefficients (row i has i entries); `m`, `e` the
    solution and error weights; `d2`, `d3` the dense-output weights (over the first
    `len(d2)` stages).
    """

    name: str
    order: int
    gamma: float
    c: tuple
    d: tuple
    a: tuple
    cc: tuple
    m: tuple
    e: tuple
    d2: tuple
    d3: tuple

    @property
    def stages(self) -> int:
        return len(self.c)

    def reuses(self, i: int) -> bool:
        """Stage i evaluates f where stage i − 1 did (same point): its f is reused."""
        if i < 2:
            return False
        prev = tuple(self.a[i - 1]) + (0.0,)
        return self.c[i] == self.c[i - 1] and tuple(self.a[i]) == prev

    @property
    def evaluations(self) -> int:
        """Vector-field evaluations per step, the linearization's f(t₀, y₀) included."""
        return 1 + sum(1 for i in range(1, self.stages) if not self.reuses(i))


_A6 = (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.687886036105895)

# RODAS4 (rodas.f, ROCOE, METH = 1): 6 stages, order 4 (embedded 3), L-stable, stiffly
# accurate (y₁ is the last stage's point plus k₆, err = k₆), stiffly accurate order-3 dense output.
RODAS4 = RosenbrockTableau(
    name="rodas4",
    order=4,
    gamma=0.25,
    c=(0.0, 0.386, 0.21, 0.63, 1.0, 1.0),
    d=(0.25, -0.1043, 0.1035, -0.3620000000000023e-01, 0.0, 0.0),
    a=(
        (),
        (1.544,),
        (0.9466785280815826, 0.2557011698983284),
        (3.314825187068521, 2.896124015972201, 0.9986419139977817),
        _A6,
        _A6 + (1.0,),
    ),
    cc=(
        (),
        (-5.6688,),
        (-2.430093356833875, -0.2063599157091915),
        (-0.1073529058151375, -9.594562251023355, -20.47028614809616),
        (7.496443313967647, -10.24680431464352, -33.99990352819905, 11.7089089320616),
        (8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054),
    ),
    m=_A6 + (1.0, 1.0),
    e=(0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
    d2=(10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823, 1.025137723295662),
    d3=(-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386, -6.594389125716872),
)

# RODAS3 (Sandu et al., Atmos. Environ. 31 (1997) 3151, as in KPP's Rosenbrock integrator
# and OrdinaryDiffEq's Rodas3): 4 stages, order 3 (embedded 2), L-stable, stiffly accurate
# (y₁ is stage 4's point plus k₄, err = k₄). Stage 2 is evaluated at (t₀, y₀) (a₂₁ = c₂ = 0),
# so only 3 evaluations are distinct, but `reuses` never merges stage 2 with stage 1 and
# `evaluations` counts 4. No dense output is published for it: d2 = d3 = ().
RODAS3 = RosenbrockTableau(
    name="rodas3",
    order=3,
    gamma=0.5,
    c=(0.0, 0.0, 1.0, 1.0),
    d=(0.5, 1.5, 0.0, 0.0),
    a=((), (0.0,), (2.0, 0.0), (2.0, 0.0, 1.0)),
    cc=((), (4.0,), (1.0, -1.0), (1.0, -1.0, -8.0 / 3.0)),
    m=(2.0, 0.0, 1.0, 1.0),
    e=(0.0, 0.0, 0.0, 1.0),
    d2=(),
    d3=(),
)

# ROS34PW2 (Rang & Angermann, BIT 45 (2005) 761, Table 4.2), transformed per Hairer-Wanner
# (a = αΓ⁻¹, c_ij = −(Γ⁻¹)_ij, m = BΓ⁻¹, e = (B − B̂)Γ⁻¹, d = Γ's row sums, c = α's): a
# W-method (order 3 with any J, used here with the exact one), 4 stages, order 3 (embedded 2,
# R(∞) ≈ 0.48), L-stable, stiffly accurate (m = a₄ + e₄ᵀ, c₄ = 1, d₄ = 0). No dense output
# is published for it: d2 = d3 = ().
ROS34PW2 = RosenbrockTableau(
    name="ros34pw2",
    order=3,
    gamma=0.435866521508459,
    c=(0.0, 0.871733043016918, 0.7315799577888524, 1.0),
    d=(0.435866521508459, -0.435866521508459, -0.4133333762338865, 0.0),
    a=(
        (),
        (2.0,),
        (1.4192173174557647, -0.2592322116729697),
        (4.18476048231916, -0.28519201735549593, 2.294280360279042),
    ),
    cc=(
        (),
        (-4.588560720558084,),
        (-4.18476048231916, 0.28519201735549593),
        (-6.368179200128359, -6.795620944466837, 2.8700986043310563),
    ),
    m=(4.18476048231916, -0.28519201735549593, 2.294280360279042, 1.0),
    e=(0.2777499476479681, -1.4032398951759992, 1.7726301276675507, 0.5),
    d2=(),
    d3=(),
)

_A3_GRK4A = (2.37708526198336, 0.1850114988899692)

# GRK4A of Kaps & Rentrop (Numer. Math. 33 (1979) 55), coefficients of Hairer's ros4.f
# (SUBROUTINE GRK4A, IWORK(2) = 3): 4 stages, order 4 (embedded 3), A-stable but not
# L-stable, not stiffly accurate. Stage 4 is evaluated where stage 3 is (same a and c), so
# 3 evaluations. ros4.f's E is B̂ − B for this method (its E₄ = −B₄: the embedded formula
# uses k₁..k₃ only); e here is its negative, m − m̂. No dense output: d2 = d3 = ().
GRK4A = RosenbrockTableau(
    name="grk4a",
    order=4,
    gamma=0.395,
    c=(0.0, 0.438, 0.87, 0.87),
    d=(0.395, -0.372672395484092, 0.06629196544571492, 0.4340946962568634),
    a=((), (1.108860759493671,), _A3_GRK4A, _A3_GRK4A + (0.0,)),
    cc=(
        (),
        (-4.920188402397641,),
        (1.055588686048583, 3.351817267668938),
        (3.846869007049313, 3.42710924126818, -2.162408848753263),
    ),
    m=(1.84568324040584, 0.1369796894360503, 0.7129097783291559, 0.6329113924050632),
    e=(-0.04831870177201765, 0.6471108651049505, -0.218687666050024, 0.6329113924050632),
    d2=(),
    d3=(),
)

_A6_RODAS5P = (
    -7.502846399306121,
    2.561846144803919,
    -11.627539656261098,
    -0.18268767659942256,
    0.030198172008377946,
)

# RODAS5P (Steinebach, BIT 63 (2023) 27; OrdinaryDiffEq.jl's RODAS5PA/C/c/d/H): 8 stages,
# 8 evaluations, order 5 (embedded 4), L-stable, stiffly accurate (y₁ is stage 8's point plus
# k₈, err = k₈). Its dense output has three rows,
#     y(s) = (1 − s) y₀ + s (y₁ + (1 − s)(H₁·k + s (H₂·k + s H₃·k))),
# one more than this class's d2/d3 form holds, so d2 = d3 = () here and the rows are kept
# in RODAS5P_DENSE.
RODAS5P = RosenbrockTableau(
    name="rodas5p",
    order=5,
    gamma=0.21193756319429014,
    c=(
        0.0, 0.6358126895828704, 0.4095798393397535, 0.9769306725060716, 0.4288403609558664,
        1.0, 1.0, 1.0,
    ),
    d=(
        0.21193756319429014, -0.42387512638858027, -0.3384627126235924, 1.8046452872882734,
        2.325825639765069, 0.0, 0.0, 0.0,
    ),
    a=(
        (),
        (3.0,),
        (2.849394379747939, 0.45842242204463923),
        (-6.954028509809101, 2.489845061869568, -10.358996098473584),
        (2.8029986275628964, 0.5072464736228206, -0.3988312541770524, -0.04721187230404641),
        _A6_RODAS5P,
        _A6_RODAS5P + (1.0,),
        _A6_RODAS5P + (1.0, 1.0),
    ),
    cc=(
        (),
        (-14.155112264123755,),
        (-17.97296035885952, -2.859693295451294),
        (147.12150275711716, -1.41221402718213, 71.68940251302358),
        (165.43517024871676, -0.4592823456491126, 42.90938336958603, -5.961986721573306),
        (24.854864614690072, -3.0009227002832186, 47.4931110020768, 5.5814197821558125, -0.6610691825249471),
        (
            30.91273214028599,
            -3.1208243349937974,
            77.79954646070892,
            34.28646028294783,
            -19.097331116725623,
            -28.087943162872662,
        ),
        (
            37.80277123390563,
            -3.2571969029072276,
            112.26918849496327,
            66.9347231244047,
            -40.06618937091002,
            -54.66780262877968,
            -9.48861652309627,
        ),
    ),
    m=_A6_RODAS5P + (1.0, 1.0, 1.0),
    e=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
    d2=(),
    d3=(),
)

# RODAS5P's dense-output rows H₁, H₂, H₃ (over its 8 stages), for the formula above.
RODAS5P_DENSE = (
    (
        25.948786856663858, -2.5579724845846235, 10.433815404888879, -2.3679251022685204,
        0.524948541321073, 1.1241088310450404, 0.4272876194431874, -0.17202221070155493,
    ),
    (
        -9.91568850695171, -0.9689944594115154, 3.0438037242978453, -24.495224566215796,
        20.176138334709044, 15.98066361424651, -6.789040303419874, -6.710236069923372,
    ),
    (
        11.419903575922262, 2.8879645146136994, 72.92137995996029, 80.12511834622643,
        -52.072871366152654, -59.78993625266729, -0.15582684282751913, 4.883087185713722,
    ),
)

TABLEAUS = {t.name: t for t in (RODAS4, RODAS3, ROS34PW2, GRK4A, RODAS5P)}
