"""A continuous-time linear system ẋ = A x + B v, z = C x + D v, with named inputs and outputs.

The container of `ModalModel.state_space` (docs/model.md §11) and of the frozen-controller loop
(`jaxfin._frequency.frozen_loop`). It sits below the modal model and imports nothing of
jaxfin's, so every stage may build one; responses, margins and files live in `_frequency`.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float


class StateSpace(eqx.Module):
    """ẋ = A x + B v, z = C x + D v (continuous time; SI units, stated by `input_units` /
    `output_units` and the states' names).

    Arrays are JAX arrays, so a `StateSpace` is a pytree: `jit`, `vmap` and `grad` pass through
    it. The names are static.

    **Fields:**
    - `A` (n_x, n_x) [1/s], `B` (n_x, n_v), `C` (n_z, n_x), `D` (n_z, n_v).
    - `states`, `inputs`, `outputs`: names (static tuples of str).
    - `input_units`, `output_units`: the unit of each input and output (static).
    - `mu`: the output weight μ [1/s] of y = θ̇ + μθ (eq 26) when an output depends on it
      (the plant's `y`, the frozen loop), else None. Written into the `.npz` / `.mat` files.
    """

    A: Float[Array, "nx nx"]
    B: Float[Array, "nx nv"]
    C: Float[Array, "nz nx"]
    D: Float[Array, "nz nv"]
    states: tuple[str, ...] = eqx.field(static=True)
    inputs: tuple[str, ...] = eqx.field(static=True)
    outputs: tuple[str, ...] = eqx.field(static=True)
    input_units: tuple[str, ...] = eqx.field(static=True)
    output_units: tuple[str, ...] = eqx.field(static=True)
    mu: Float[Array, ""] | None = None

    def __check_init__(self):
        nx, nv, nz = len(self.states), len(self.inputs), len(self.outputs)
        for name, x, shape in (("A", self.A, (nx, nx)), ("B", self.B, (nx, nv)), ("C", self.C, (nz, nx)),
                               ("D", self.D, (nz, nv))):
            if x.shape[-2:] != shape:
                raise ValueError(f"StateSpace.{name} has shape {x.shape}: must end in {shape} "
                                 f"({nx} states, {nv} inputs, {nz} outputs)")
        if len(self.input_units) != nv or len(self.output_units) != nz:
            raise ValueError("StateSpace: one unit per input and per output")

    def select(self, outputs: tuple[str, ...] | str, inputs: tuple[str, ...] | str) -> "StateSpace":
        """The subsystem from the named `inputs` to the named `outputs` (same states)."""
        outputs = (outputs,) if isinstance(outputs, str) else tuple(outputs)
        inputs = (inputs,) if isinstance(inputs, str) else tuple(inputs)
        for kind, names, have in (("output", outputs, self.outputs), ("input", inputs, self.inputs)):
            for n in names:
                if n not in have:
                    raise ValueError(f"StateSpace has no {kind} {n!r}: valid: {', '.join(have)}")
        io = np.array([self.outputs.index(n) for n in outputs])
        ii = np.array([self.inputs.index(n) for n in inputs])
        return StateSpace(  # `...`: a batched system (leading sample axes) selects the same way
            A=self.A, B=self.B[..., ii], C=self.C[..., io, :], D=self.D[..., io, :][..., ii], states=self.states, inputs=inputs,
            outputs=outputs, input_units=tuple(self.input_units[i] for i in ii),
            output_units=tuple(self.output_units[i] for i in io), mu=self.mu,
        )

    def to_control(self):
        """This system as a python-control `StateSpace` (`control.ss`), with the same state,
        input and output names.

        **Raises:** `ImportError` (one line: `pip install control`) without python-control.
        """
        # python-control is optional (the `[control]` extra, like pandas for `.to_pandas()`):
        # imported here, when asked for, so that jaxfin imports and runs without it.
        try:
            import control
        except ImportError:
            raise ImportError('to_control() needs python-control, an optional dependency: pip install control '
                              '(or pip install "jaxfin[control]")') from None
        return control.ss(np.asarray(self.A), np.asarray(self.B), np.asarray(self.C), np.asarray(self.D),
                          states=list(self.states), inputs=list(self.inputs), outputs=list(self.outputs))

