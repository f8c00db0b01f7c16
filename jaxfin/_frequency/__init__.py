"""The plant in the frequency domain (docs/model.md §11, docs/frequency.md), one concept a file:

- `response`: the grid, G(jω) of a state space, the plant's modal-sum response, ensembles;
- `margins`: gain and phase margins of a SISO loop, the delay exact on the jω axis;
- `loop`: the loop of the frozen controller, with the simulator's Padé delay;
- `shapes`: the mode shapes along the beam;
- `files`: the state-space files.

Data flow: modal model (`ModalModel.state_space`) → here → figures (`jaxfin._plot.frequency`)
→ `jaxfin modal`. The names below are the package's (`jaxfin._frequency.X`, as before the split).
"""

from .files import state_space_arrays as state_space_arrays, write_state_space as write_state_space
from .loop import FrozenLoop as FrozenLoop, frozen_loop as frozen_loop, pade_delay as pade_delay
from .margins import Margins as Margins, stability_margins as stability_margins
from .response import (
    EnsembleResponse as EnsembleResponse,
    PlantResponse as PlantResponse,
    ensemble_response as ensemble_response,
    frequency_grid as frequency_grid,
    frequency_response as frequency_response,
    magnitude_phase as magnitude_phase,
    plant_response as plant_response,
)
from .shapes import ModeShapes as ModeShapes, mode_shapes as mode_shapes
